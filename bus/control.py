"""The one control protocol: a process serves commands on ``microforce/<s>/control/<process>``.

A client sends a `ControlRequest` as a query's payload and gets one `ControlReply` per
process that serves the key (`ask`). A server's handler gets a `ControlCall` on its main
thread and answers it with `reply` or `refuse`, at once or later (the estimator's tare
answers once it has averaged the samples asked for); a call still open when the process
stops is refused ("stopping"). Every answer is an ordinary reply on the sensor's own key,
so replies from several processes or sensors can be told apart.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import zenoh

from microforce.bus import keys
from microforce.bus.errors import (
    CommandRefusedError,
    ConfigError,
    MessageError,
    NoAnswerError,
)
from microforce.bus.messages import (
    CONTROL_REPLY_SCHEMA,
    CONTROL_SCHEMA,
    ControlReply,
    ControlRequest,
)

log = logging.getLogger("microforce")
JSON = zenoh.Encoding.APPLICATION_JSON


@dataclass(eq=False)
class ControlCall:
    """One command received by a process, to be answered exactly once."""

    query: zenoh.Query
    process: str
    sensor: str
    request: ControlRequest
    answered: bool = field(default=False, init=False)

    @property
    def command(self) -> str:
        return self.request.command

    def reply(self, result: Mapping[str, Any] | None = None) -> None:
        """The command was done; `result` says what came of it."""
        self._answer(
            ControlReply(self.process, self.sensor, self.command, True, None, result or {})
        )

    def refuse(self, error: str) -> None:
        """The command cannot be done; `error` says why (one line, logged)."""
        log.error("control %s %s: %s", self.sensor, self.command, error)
        self._answer(ControlReply(self.process, self.sensor, self.command, False, error))

    def decline(self) -> None:
        """Not this process's to answer (another estimator shard owns the sensor): no reply,
        the owner's is the one the caller gets."""
        if not self.answered:
            self.answered = True
            self.query.drop()

    def _answer(self, reply: ControlReply) -> None:
        if self.answered:
            return
        self.answered = True
        try:
            self.query.reply(
                keys.control_key(self.sensor, self.process),
                reply.to_json(),
                encoding=JSON.with_schema(CONTROL_REPLY_SCHEMA),
            )
        except zenoh.ZError as error:  # the querier gave up (timeout) or the session closes
            log.warning(
                "control %s %s: the reply was not sent: %s", self.sensor, self.command, error
            )
        finally:
            self.query.drop()


def call_from_query(query: zenoh.Query, process: str, served: str) -> ControlCall | None:
    """The `ControlCall` a query carries, for a queryable that serves sensor `served` ('*':
    any, the query's key names which); a malformed one is refused here (None)."""
    sensor = served
    if served == "*":
        try:
            sensor = keys.check_sensor(keys.parse_key(str(query.key_expr)).sensor)
        except ConfigError as error:  # a wildcard or a foreign key
            _refuse_raw(query, process, f"name one sensor in the key ({error})")
            return None
    payload = query.payload
    try:
        if payload is None:
            raise MessageError('no payload: send {"schema": "microforce.control.v1", ...}')
        request = ControlRequest.from_json(payload.to_bytes())
    except MessageError as error:
        call = ControlCall(query, process, sensor, ControlRequest("?"))
        call.refuse(f"not a control request: {error}")
        return None
    return ControlCall(query, process, sensor, request)


def _refuse_raw(query: zenoh.Query, process: str, error: str) -> None:
    log.error("control: %s", error)
    try:
        reply = ControlReply(process, "?", "?", False, error)
        query.reply_err(reply.to_json(), encoding=JSON.with_schema(CONTROL_REPLY_SCHEMA))
    except zenoh.ZError:
        pass
    finally:
        query.drop()


def ask(
    session: zenoh.Session,
    *,
    sensor: str,
    process: str,
    request: ControlRequest,
    timeout_secs: float,
) -> list[ControlReply]:
    """Send `request` to every `process` serving `sensor` ('*': every sensor); return their
    replies. Raises `NoAnswerError` if none answered in time and `CommandRefusedError` if
    any refused (its message names each refusal)."""
    key = keys.control_key(sensor, process)
    replies: list[ControlReply] = []
    refused: list[str] = []
    for answer in session.get(
        key,
        payload=request.to_json(),
        encoding=JSON.with_schema(CONTROL_SCHEMA),
        timeout=timeout_secs,
    ):
        sample = answer.ok if answer.ok is not None else answer.err
        if sample is None:
            continue
        try:
            reply = ControlReply.from_json(sample.payload.to_bytes())
        except MessageError as error:
            text = sample.payload.to_string() if answer.ok is None else str(error)
            if text != "Timeout":  # Zenoh's own word for a queryable that did not answer
                refused.append(f"{key}: {text}")
            continue
        replies.append(reply)
        if not reply.ok:
            refused.append(f"{reply.process} {reply.sensor}: {reply.error}")
    if refused:
        raise CommandRefusedError(f"{request.command} refused: " + "; ".join(refused))
    if not replies:
        raise NoAnswerError(
            f"no {process} answered on {key} within {timeout_secs:g} s "
            "(is one running, on this router?)"
        )
    return replies
