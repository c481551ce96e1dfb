"""The C reference in docs/serial-protocol.md compiles, and the packets it writes are the ones
the host's decoder reads: a board's firmware can be written from that page."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from microforce.acquire.serialproto import BinaryDecoder, encode_packet
from tests.conftest import ROOT, require_tool

pytestmark = pytest.mark.e2e

MAIN = r"""
#include <stdio.h>
int main(void)
{
    printf("%04X\n", mf_crc16((const uint8_t *)"123456789", 9));
    int32_t v_in[64], v_out[64];
    for (int i = 0; i < 64; i++) {
        v_in[i] = (int32_t)(i * 131071 - 4000000);
        v_out[i] = (int32_t)(32767 - i * 1031);
    }
    uint8_t out[14 + 8 * 64];
    size_t n = mf_packet(out, 4294967290u, v_in, v_out, 64, 2);
    for (size_t i = 0; i < n; i++)
        printf("%02X", out[i]);
    printf("\n");
    return 0;
}
"""


def test_the_documented_c_code_writes_packets_the_host_decodes(tmp_path: Path) -> None:
    cc = require_tool("cc", "compiles the C reference of docs/serial-protocol.md")
    doc = (ROOT / "docs" / "serial-protocol.md").read_text()
    (code,) = re.findall(r"```c\n(.*?)```", doc, flags=re.DOTALL)
    source = tmp_path / "mf_packet.c"
    source.write_text(code + MAIN)
    binary = tmp_path / "mf_packet"
    build = subprocess.run(
        [cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-o", str(binary), str(source)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert build.returncode == 0, build.stderr
    crc_line, packet_line = subprocess.run(
        [str(binary)], capture_output=True, text=True, timeout=10, check=True
    ).stdout.split()
    assert crc_line == "29B1"
    i = np.arange(64)
    v_in, v_out = i * 131071 - 4_000_000, 32767 - i * 1031
    packet = bytes.fromhex(packet_line)
    assert packet == encode_packet(4294967290, v_in, v_out, status=2)
    (chunk,) = BinaryDecoder().feed(packet)
    assert chunk.index == 4294967290
    assert chunk.v_in.tolist() == v_in.tolist() and chunk.v_out.tolist() == v_out.tolist()
    assert chunk.rail is not None and chunk.rail.all()
