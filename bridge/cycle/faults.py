"""Seeded fault injection on the frames of a cycle (the scenario's ``[faults]``; docs/faults.md).

Pure: frames in, frames out, no clock. Each rule (one stream, optionally one node) applies netem's
kinds: Bernoulli ``loss``, Gilbert–Elliott burst loss (``gemodel`` p, r, 1−h, 1−k, stepped as netem's
``loss_gilb_ell`` does: the loss draw uses the state before the transition), ``corrupt`` (one random
bit of the data flipped, as netem does) and ``duplicate``. Every rule and kind draws from a random
stream of its own (seeded from the scenario's seed, the rule's index and the kind) and draws for every
frame the rule matches, whatever the other draws decided: adding a fault never changes another's
pattern, and a run is reproducible bit for bit.
"""

from __future__ import annotations

import random
from collections.abc import Iterable
from typing import Any

from bridge.cycle.stats import stream_of_id
from bridge.protocol import (
    SYNC_MODULUS,
    DriveCodec,
    E2EReceiver,
    Feedback,
    FeedbackLink,
    FeedbackMotor,
    FrameError,
    Sync,
    counter_for_cycle,
    layout,
)
from bridge.transport import Frame
from bridge.transport.frame import trusted_frame

KINDS = ("loss", "corrupt", "duplicate", "duplicate_of_corrupted", "link_down", "stall_held")
#: The streams a drive sends to the controller (what a stalled controller does not take in).
_TO_CONTROLLER = frozenset(("feedback", "status", "sync", "config"))


class FaultConfigError(ValueError):
    """A fault the scenario asks for that could not be detected or applied (one line)."""


def check_corruption_detectable(rules: Iterable[Any], feedback_layout: str) -> None:
    """Corruption only where the frames carry a CRC: elsewhere a flipped bit is a silent wrong value."""
    feedback = {
        "compact": [layout.FEEDBACK_COMPACT],
        "split": [layout.FEEDBACK_LINK, layout.FEEDBACK_MOTOR],
        "fd": [layout.FEEDBACK_FD],
    }[feedback_layout]
    with_crc = {
        "command": layout.TORQUE_COMMAND.crc,
        "feedback": all(spec.crc for spec in feedback),
        "status": layout.DRIVE_STATUS.crc and layout.DRIVE_COUNTERS.crc,
        "sync": layout.SYNC.crc,
    }
    for index, rule in enumerate(rules):
        if rule.corrupt and not with_crc[rule.stream]:
            raise FaultConfigError(
                f"faults.rule[{index}].corrupt: the {rule.stream} frames of this scenario carry no CRC "
                f"(feedback layout {feedback_layout!r}), so a corrupted one could not be detected; "
                "corrupt the command stream, or feedback with drive.feedback_layout = 'split' or 'fd'"
            )


class _Rule:
    def __init__(self, spec: Any, seed: int, index: int) -> None:
        self.stream = spec.stream
        self.node = spec.node
        self.loss = spec.loss / 100.0
        self.corrupt = spec.corrupt / 100.0
        self.duplicate = spec.duplicate / 100.0
        self.gemodel = None if spec.gemodel is None else [value / 100.0 for value in spec.gemodel]
        self.bad = False  # Gilbert-Elliott state
        # One stream per kind: str seeds are hashed by random.Random deterministically (SHA-512).
        self.rng = {
            kind: random.Random(f"fjr-faults/{seed}/{index}/{kind}")
            for kind in ("loss", "corrupt", "duplicate", "gemodel")
        }

    def matches(self, stream: str, node: int) -> bool:
        return stream == self.stream and (self.node is None or node == self.node)

    def lose(self) -> bool:
        lost = self.rng["loss"].random() < self.loss if self.loss else False
        if self.gemodel is not None:
            p, r, one_minus_h, one_minus_k = self.gemodel
            draw = self.rng["gemodel"]
            transition, loss = draw.random(), draw.random()
            if self.bad:
                self.bad = not transition < r
                lost = loss < one_minus_h or lost
            else:
                self.bad = transition < p
                lost = loss < one_minus_k or lost
        return lost


class FaultInjector:
    """Applies the scenario's fault rules to frames, counting what it injected per stream and kind."""

    def __init__(self, spec: Any) -> None:
        self.seed = spec.seed
        self._rules = [_Rule(rule, spec.seed, index) for index, rule in enumerate(spec.rule)]
        # Link down: every frame, both ways, within [at, at + duration) of simulated time. The
        # bounds are compared in whole microseconds, so k·dt lands on the side it should.
        self._down = [
            (round(event.at_s * 1e6), round((event.at_s + event.duration_ms / 1000.0) * 1e6))
            for event in getattr(spec, "event", ())
            if event.kind == "link_down"
        ]
        # Controller stall: what is sent to the controller within the stall waits for its end, then
        # arrives at once, in order, before that cycle's own frames (it processes nothing meanwhile).
        self._stalls = [
            (round(event.at_s * 1e6), round((event.at_s + event.duration_ms / 1000.0) * 1e6))
            for event in getattr(spec, "event", ())
            if event.kind == "controller_stall"
        ]
        self._held: list[Frame] = []
        self.injected: dict[str, dict[str, int]] = {}

    @property
    def active(self) -> bool:
        return bool(self._rules or self._down or self._stalls)

    def _count(self, stream: str, kind: str) -> None:
        counts = self.injected.setdefault(stream, dict.fromkeys(KINDS, 0))
        counts[kind] += 1

    def apply(self, frames: Iterable[Frame], time_s: float = 0.0) -> list[Frame]:
        """The frames as they arrive after the faults: some lost, some corrupted, some twice.

        ``time_s``: the simulated time of the cycle they belong to (for the timeline's events).
        """
        out: list[Frame] = []
        now_us = round(time_s * 1e6)
        down = any(start <= now_us < end for start, end in self._down)
        stalled = any(start <= now_us < end for start, end in self._stalls)
        if self._held and not stalled:
            out += self._held  # the stall is over: the backlog first, in the order it was sent
            self._held = []
        for frame in frames:
            stream, node = stream_of_id(frame.arbitration_id), frame.arbitration_id & 0x7F
            if stalled and stream in _TO_CONTROLLER:
                self._count(stream, "stall_held")
                self._held.append(frame)
                continue
            if down:
                self._count(stream, "link_down")
                continue  # the link is down: nothing arrives, and no rule draws (in every loop alike)
            lost = corrupt_bit = None
            duplicated = False
            for rule in self._rules:
                if not rule.matches(stream, node):
                    continue
                if rule.lose():
                    lost = True
                # Drawn for every matching frame (independent of the loss draw above).
                corrupt_draw, bit_draw = rule.rng["corrupt"].random(), rule.rng["corrupt"].random()
                if rule.corrupt and corrupt_draw < rule.corrupt and frame.data:
                    corrupt_bit = int(bit_draw * 8 * len(frame.data))
                if rule.duplicate and rule.rng["duplicate"].random() < rule.duplicate:
                    duplicated = True
            if lost:
                self._count(stream, "loss")
                continue
            if corrupt_bit is not None:
                data = bytearray(frame.data)
                data[corrupt_bit // 8] ^= 1 << (corrupt_bit % 8)
                frame = trusted_frame(
                    frame.arbitration_id, bytes(data), frame.is_fd, frame.is_extended_id, frame.timestamp
                )
                self._count(stream, "corrupt")
            out.append(frame)
            if duplicated:
                out.append(frame)
                self._count(stream, "duplicate")
                if corrupt_bit is not None:
                    # The copy is corrupted too: the receiver sees two corrupted frames, no duplicate.
                    self._count(stream, "corrupt")
                    self._count(stream, "duplicate_of_corrupted")
        return out

    def report(self) -> dict[str, Any]:
        """For summary.json: ``seed`` and per stream ``injected`` counts per kind: ``corrupt`` counts
        every corrupted frame delivered (a corrupted frame that is also duplicated: two), and
        ``duplicate_of_corrupted`` the duplicates the receiver sees as corrupted, not as duplicates."""
        result: dict[str, Any] = {"seed": self.seed}
        for stream, counts in sorted(self.injected.items()):
            result[stream] = {"injected": dict(counts)}
        return result


class ControllerView:
    """How many cycles the controller will answer, from the frames the faults let through.

    A drive host in lockstep waits for each cycle's commands; when the faults took what the
    controller needs (a feedback frame, the Sync, or — after a loss — a feedback frame its alive
    counter check refuses), no command comes, and when a stalled controller's backlog arrives at
    once it answers many cycles. Waiting for anything else would cost the lockstep timeout in
    wall time, or leave answers in the queue for the next cycle. This replays the controller's own
    rule (bridge.cycle.controller_side: Sync k makes cycle k pending, answered once every node's
    feedback with that cycle's counter is in, each counter taken only when its E2E check says
    usable; a repeated Sync is ignored) with receivers of the same kind.
    """

    def __init__(self, codec: DriveCodec, node_ids: list[int]) -> None:
        self._codec = codec
        self._index = {node: i for i, node in enumerate(node_ids)}
        self._link = [E2EReceiver(f"FeedbackLink_N{node}") for node in node_ids]
        self._motor = [E2EReceiver(f"FeedbackMotor_N{node}") for node in node_ids]
        self._link_counter = [-1] * len(node_ids)
        self._motor_counter = [-1] * len(node_ids)
        self._last_sync: int | None = None
        self._pending: int | None = None

    def _complete(self, cycle: int) -> bool:
        expected = counter_for_cycle(cycle)
        return all(c == expected for c in self._link_counter) and all(
            c == expected for c in self._motor_counter
        )

    def answered_cycles(self, frames: Iterable[Frame]) -> int:
        """How many cycles the controller answers on receiving these frames (in the order sent)."""
        served = 0
        for frame in frames:
            try:
                message = self._codec.decode(frame.arbitration_id, frame.data)
            except FrameError:
                continue  # refused by the controller's decoder too (CRC, range)
            if isinstance(message, Sync):
                wrapped = message.cycle % SYNC_MODULUS
                if self._last_sync is None:
                    cycle = message.cycle
                else:
                    delta = (wrapped - self._last_sync) % SYNC_MODULUS
                    if delta == 0:
                        continue  # a repeated Sync: already answered
                    cycle = self._last_sync + delta
                self._last_sync = cycle
                self._pending = cycle
            else:
                index = self._index.get(getattr(message, "node_id", -1))
                if index is None or not isinstance(message, (FeedbackLink, FeedbackMotor, Feedback)):
                    continue
                if (
                    isinstance(message, (FeedbackLink, Feedback))
                    and self._link[index].check(message.counter).usable
                ):
                    self._link_counter[index] = message.counter
                if (
                    isinstance(message, (FeedbackMotor, Feedback))
                    and self._motor[index].check(message.counter).usable
                ):
                    self._motor_counter[index] = message.counter
            if self._pending is not None and self._complete(self._pending):
                served += 1
                self._pending = None
        return served
