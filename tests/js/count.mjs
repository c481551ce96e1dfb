// Reads a microforce recording with an independent MCAP implementation (@mcap/core, the
// TypeScript reader), validating every CRC, and prints one JSON object:
//   {"indexed": {topic: count}, "streamed": {topic: count}, "statistics": {topic: count},
//    "frames": {topic: {"first_seq", "last_seq", "gaps"}}, "schemas": [name, ...]}
// Usage: node count.mjs FILE.mcap
import { open } from "node:fs/promises";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { decompress } from "fzstd";

const decompressHandlers = {
  zstd: (data, size) => decompress(data, new Uint8Array(Number(size))),
};

async function indexed(handle) {
  const stat = await handle.stat();
  const readable = {
    size: async () => BigInt(stat.size),
    read: async (offset, length) => {
      const buffer = new Uint8Array(Number(length));
      await handle.read(buffer, 0, Number(length), Number(offset));
      return buffer;
    },
  };
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  const counts = {};
  const frames = {};
  for await (const message of reader.readMessages({ validateCrcs: true })) {
    const channel = reader.channelsById.get(message.channelId);
    counts[channel.topic] = (counts[channel.topic] ?? 0) + 1;
    if (channel.messageEncoding === "microforce.frame.v1") {
      const view = new DataView(message.data.buffer, message.data.byteOffset, 16);
      const seq = view.getBigUint64(8, true);
      const f = (frames[channel.topic] ??= { first_seq: seq, last_seq: null, gaps: 0 });
      if (f.last_seq !== null && seq !== f.last_seq + 1n) f.gaps += 1;
      f.last_seq = seq;
    }
  }
  const statistics = {};
  for (const [id, count] of reader.statistics?.channelMessageCounts ?? []) {
    const topic = reader.channelsById.get(id).topic;
    statistics[topic] = (statistics[topic] ?? 0) + Number(count);
  }
  const schemas = [...reader.schemasById.values()].map((s) => s.name);
  for (const f of Object.values(frames)) {
    f.first_seq = Number(f.first_seq);
    f.last_seq = Number(f.last_seq);
  }
  return { counts, statistics, frames, schemas };
}

async function streamed(path) {
  const data = new Uint8Array(await (await import("node:fs/promises")).readFile(path));
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(data);
  const topics = new Map();
  const counts = {};
  let record;
  let footer = false;
  while ((record = reader.nextRecord()) !== undefined) {
    if (record.type === "Channel") topics.set(record.id, record.topic);
    if (record.type === "Message") {
      const topic = topics.get(record.channelId);
      counts[topic] = (counts[topic] ?? 0) + 1;
    }
    if (record.type === "Footer") footer = true;
  }
  if (!footer || !reader.done()) throw new Error("stream ended before the footer");
  return counts;
}

const path = process.argv[2];
const handle = await open(path, "r");
try {
  const result = await indexed(handle);
  const streamedCounts = await streamed(path);
  console.log(
    JSON.stringify({
      indexed: result.counts,
      streamed: streamedCounts,
      statistics: result.statistics,
      frames: result.frames,
      schemas: result.schemas,
    }),
  );
} finally {
  await handle.close();
}
