"""Seeded fault injection on the frames of a cycle (the scenario's ``[faults]``; docs/faults.md).

Pure: frames in, frames out, no clock. Each rule (one stream, optionally one node) applies netem's
kinds: Bernoulli ``loss``, Gilbert–Elliott burst loss (``gemodel`` p, r, 1−h, 1−k, stepped as netem's
``loss_gilb_ell`` does: the loss draw uses the state before the transition), ``corrupt`` (one random
bit of the data flipped, as netem does), ``duplicate``, and ``delay_ms`` + ``jitter_ms`` (uniform or
normal) with ``reorder`` (that share of the frames sent at once, the others delayed: netem's reorder).
Every rule and kind draws from a random stream of its own (seeded from the scenario's seed, the rule's
index and the kind) and draws for every frame the rule matches, whatever the other draws decided:
adding a fault never changes another's pattern, and a run is reproducible bit for bit.

Delay is simulated time (lockstep): a frame sent in the cycle at t with delay d arrives at t + d (whole
µs) and is handed over in the first cycle whose time is not before that — cycle k + ⌈d / dt⌉ — before
that cycle's own frames, the delayed ones in order of arrival (then of sending). A command delayed at
all therefore misses the cycle it answers (the drive steps at once in lockstep). Jitter reorders
frames as it does in netem.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Iterable
from typing import Any

from bridge.cycle.stats import stream_of_id
from bridge.protocol import (
    SYNC_MODULUS,
    DriveCodec,
    DriveState,
    DriveStatus,
    E2EReceiver,
    E2EStatus,
    Feedback,
    FeedbackLink,
    FeedbackMotor,
    FrameError,
    Sync,
    SyncReceiver,
    counter_for_cycle,
    layout,
)
from bridge.transport import Frame
from bridge.transport.frame import trusted_frame

KINDS = (
    "loss",
    "corrupt",
    "duplicate",
    "duplicate_of_corrupted",
    "delay",
    "reorder",
    "overtaken",
    "delayed_at_end",
    "link_down",
    "stall_held",
    "drive_off",
)
#: A frame's (stream, node) from its arbitration id: each drive profile has its own ids.
Classify = Callable[[int], tuple[str, int]]


def fjr_stream_and_node(arbitration_id: int) -> tuple[str, int]:
    """The fjr protocol's ids: the function in the high bits, the node in the low 7."""
    return stream_of_id(arbitration_id), arbitration_id & 0x7F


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
        "config": layout.TORQUE_LIMIT_CONFIG.crc and layout.TORQUE_LIMIT_ACK.crc,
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
        direction = getattr(spec, "direction", None)  # "to_drive" | "to_controller" | None: both
        self.toward = None if direction is None else direction.removeprefix("to_")
        self.loss = spec.loss / 100.0
        self.corrupt = spec.corrupt / 100.0
        self.duplicate = spec.duplicate / 100.0
        self.gemodel = None if spec.gemodel is None else [value / 100.0 for value in spec.gemodel]
        self.bad = False  # Gilbert-Elliott state
        self.delay_us = round(getattr(spec, "delay_ms", 0.0) * 1000.0)
        self.jitter_us = getattr(spec, "jitter_ms", 0.0) * 1000.0
        self.normal = getattr(spec, "distribution", "uniform") == "normal"
        self.reorder = getattr(spec, "reorder", 0.0) / 100.0
        self.delays = bool(self.delay_us or self.jitter_us)
        # One stream per kind: str seeds are hashed by random.Random deterministically (SHA-512).
        self.rng = {
            kind: random.Random(f"fjr-faults/{seed}/{index}/{kind}")
            for kind in ("loss", "corrupt", "duplicate", "gemodel", "delay", "reorder")
        }

    def matches(self, stream: str, node: int, toward: str) -> bool:
        return (
            stream == self.stream
            and (self.node is None or node == self.node)
            and (self.toward is None or toward == self.toward)
        )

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

    def delay(self) -> tuple[int, bool]:
        """(this frame's delay in µs, whether netem's reorder sent it at once instead)."""
        if self.reorder and self.rng["reorder"].random() < self.reorder:
            if self.jitter_us:
                self.rng["delay"].random()  # drawn for every frame: the jitter's pattern stays
            return 0, True
        delay = float(self.delay_us)
        if self.jitter_us:
            draw = self.rng["delay"]
            if self.normal:
                delay += draw.gauss(0.0, self.jitter_us)
            else:
                delay += (2.0 * draw.random() - 1.0) * self.jitter_us
        return max(0, round(delay)), False


class FaultInjector:
    """Applies the scenario's fault rules to frames, counting what it injected per stream and kind."""

    def __init__(self, spec: Any, classify: Classify = fjr_stream_and_node) -> None:
        self.seed = spec.seed
        self._classify = classify  # the drive profile's ids (DriveSide.stream_and_node)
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
        # Drive reboot: the node's power is off within the window (nothing to or from it; Sync, which
        # the emulator's bus master sends, goes on); its state is lost at the start (boots_due).
        self._off = [
            (round(event.at_s * 1e6), round((event.at_s + event.duration_ms / 1000.0) * 1e6), event.node)
            for event in getattr(spec, "event", ())
            if event.kind == "drive_reboot"
        ]
        self._booted: set[int] = set()  # indices into _off whose power loss was handed out
        self._held: list[Frame] = []
        # Delayed frames on their way: (arrival µs, sending order, toward, frame, corrupted).
        self._delayed: list[tuple[int, int, str, Frame, bool]] = []
        self._sent = 0  # sending order of every frame given to apply()
        self._latest: dict[int, int] = {}  # per arbitration id: the latest sending order delivered
        self.injected: dict[str, dict[str, int]] = {}

    @property
    def active(self) -> bool:
        return bool(self._rules or self._down or self._stalls or self._off)

    def reboots_due(self, time_s: float, node_ids: Iterable[int]) -> list[int]:
        """The drives whose power goes off in the cycle at ``time_s`` (each once): the caller resets
        them (DriveSide.reboot) before the cycle's frames."""
        now_us = round(time_s * 1e6)
        due: list[int] = []
        for index, (start, end, node) in enumerate(self._off):
            if index not in self._booted and start <= now_us < end:
                self._booted.add(index)
                due += list(node_ids) if node is None else [node]
        return due

    def _powered_off(self, now_us: int, stream: str, node: int) -> bool:
        if stream == "sync":
            return False
        return any(start <= now_us < end and (off in (None, node)) for start, end, off in self._off)

    def _count(self, stream: str, kind: str) -> None:
        counts = self.injected.setdefault(stream, dict.fromkeys(KINDS, 0))
        counts[kind] += 1

    def next_due_s(self, toward: str) -> float | None:
        """Realtime (``wall_s`` given to :meth:`apply`): when the next delayed frame going ``toward``
        is due, on the same clock (None: none on its way); the host wakes then to hand it over."""
        due = [held[0] for held in self._delayed if held[2] == toward]
        return min(due) / 1e6 if due else None

    def apply(
        self,
        frames: Iterable[Frame],
        time_s: float = 0.0,
        toward: str | None = None,
        wall_s: float | None = None,
    ) -> list[Frame]:
        """The frames as they arrive after the faults: some lost, some corrupted, some twice, some
        later (and the earlier cycles' delayed frames that arrive now, first).

        ``time_s``: the simulated time of the cycle they belong to (for delays and the timeline's
        events). ``toward``: ``"controller"`` or ``"drive"``, which way these frames go (for the
        delayed frames due now; taken from the first frame when not given). Call it every cycle for
        each direction, with no frames too, so that delayed frames arrive when due.

        ``wall_s`` (realtime): delays run on this clock (seconds, :func:`time.monotonic`) instead of
        simulated time; a delayed frame is handed over by the first call at or after its due time
        (see :meth:`next_due_s`), stamped with that time as its arrival.
        """
        frames = list(frames)
        if toward is None:
            if not frames:
                return []
            toward = "drive" if self._classify(frames[0].arbitration_id)[0] == "command" else "controller"
        out: list[Frame] = []
        now_us = round(time_s * 1e6)
        clock_us = now_us if wall_s is None else round(wall_s * 1e6)  # what delays run on
        down = any(start <= now_us < end for start, end in self._down)
        stalled = toward == "controller" and any(start <= now_us < end for start, end in self._stalls)
        if self._held and not stalled and toward == "controller":
            out += self._held  # the stall is over: the backlog first, in the order it was sent
            self._held = []
        if self._delayed:
            due = [held for held in self._delayed if held[2] == toward and held[0] <= clock_us]
            if due:
                self._delayed = [held for held in self._delayed if held not in due]
                for _arrival, order, _toward, frame, corrupted in sorted(due, key=lambda held: held[:2]):
                    if wall_s is not None:  # it arrives now, not when it was sent
                        frame = trusted_frame(
                            frame.arbitration_id,
                            frame.data,
                            frame.is_fd,
                            frame.is_extended_id,
                            wall_s,
                            frame.is_remote,
                        )
                    self._arrive(frame, order, corrupted, stalled, out)
        for frame in frames:
            order = self._sent
            self._sent += 1
            stream, node = self._classify(frame.arbitration_id)
            if stalled:  # (frames toward the controller only)
                self._count(stream, "stall_held")
                self._held.append(frame)
                continue
            if down:
                self._count(stream, "link_down")
                continue  # the link is down: nothing arrives, and no rule draws (in every loop alike)
            if self._off and self._powered_off(now_us, stream, node):
                self._count(stream, "drive_off")
                continue  # its drive has no power: it sends nothing and takes nothing in
            lost = corrupt_bit = None
            duplicated = False
            delay_us = 0
            for rule in self._rules:
                if not rule.matches(stream, node, toward):
                    continue
                if rule.lose():
                    lost = True
                # Drawn for every matching frame (independent of the loss draw above).
                corrupt_draw, bit_draw = rule.rng["corrupt"].random(), rule.rng["corrupt"].random()
                if rule.corrupt and corrupt_draw < rule.corrupt and frame.data:
                    corrupt_bit = int(bit_draw * 8 * len(frame.data))
                if rule.duplicate and rule.rng["duplicate"].random() < rule.duplicate:
                    duplicated = True
                if rule.delays:
                    rule_delay, at_once = rule.delay()
                    if at_once and not lost:
                        self._count(stream, "reorder")
                    delay_us = max(delay_us, rule_delay)  # several rules: the longest delay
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
            copies = [frame, frame] if duplicated else [frame]
            if duplicated:
                self._count(stream, "duplicate")
                if corrupt_bit is not None:
                    # The copy is corrupted too: the receiver sees two corrupted frames, no duplicate.
                    self._count(stream, "corrupt")
                    self._count(stream, "duplicate_of_corrupted")
            for copy in copies:
                if delay_us > 0:
                    self._count(stream, "delay")
                    self._delayed.append((clock_us + delay_us, order, toward, copy, corrupt_bit is not None))
                else:
                    self._arrive(copy, order, corrupt_bit is not None, stalled, out)
        return out

    def _arrive(self, frame: Frame, order: int, corrupted: bool, stalled: bool, out: list[Frame]) -> None:
        """A frame reaches its receiver (or, during a stall, the controller's backlog)."""
        stream = self._classify(frame.arbitration_id)[0]
        if stalled:  # (frames toward the controller only)
            self._count(stream, "stall_held")
            self._held.append(frame)
            return
        if not corrupted:  # a corrupted frame is refused by its CRC: its receiver never orders it
            latest = self._latest.get(frame.arbitration_id, -1)
            if order < latest:
                self._count(stream, "overtaken")  # a later frame of its kind and node came first
            else:
                self._latest[frame.arbitration_id] = order
        out.append(frame)

    def report(self) -> dict[str, Any]:
        """For summary.json: ``seed`` and per stream ``injected`` counts per kind: ``corrupt`` counts
        every corrupted frame delivered (a corrupted frame that is also duplicated: two),
        ``duplicate_of_corrupted`` the duplicates the receiver sees as corrupted, not as duplicates;
        ``delay`` the frames handed over in a later cycle, ``reorder`` those netem's reorder sent at
        once, ``overtaken`` those that arrived after a later one of the same id (what the receivers
        can count as reordered), ``delayed_at_end`` those still on their way when the run ended.
        Call once, at the end."""
        for _arrival, _order, _toward, frame, _corrupted in self._delayed:
            self._count(self._classify(frame.arbitration_id)[0], "delayed_at_end")
        self._delayed = []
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
    usable; a repeated or overtaken Sync is ignored) with receivers of the same kind.
    """

    def __init__(self, codec: DriveCodec, node_ids: list[int]) -> None:
        self._codec = codec
        self._index = {node: i for i, node in enumerate(node_ids)}
        self._link = [E2EReceiver(f"FeedbackLink_N{node}") for node in node_ids]
        self._motor = [E2EReceiver(f"FeedbackMotor_N{node}") for node in node_ids]
        self._link_counter = [-1] * len(node_ids)
        self._motor_counter = [-1] * len(node_ids)
        self._sync = SyncReceiver(SYNC_MODULUS)
        self._pending: int | None = None
        #: TorqueLimitConfig frames the controller sends (one per NOT_CONFIGURED status it reads).
        self.config_replies = 0

    def _complete(self, cycle: int) -> bool:
        expected = counter_for_cycle(cycle)
        return all(c == expected for c in self._link_counter) and all(
            c == expected for c in self._motor_counter
        )

    def frames_answered(self, frames: Iterable[Frame]) -> int:
        """How many frames the controller sends back on receiving these: one command per node for
        each cycle it answers, and one configuration per rebooted drive's status."""
        before = self.config_replies
        cycles = self.answered_cycles(frames)
        return cycles * len(self._index) + self.config_replies - before

    def answered_cycles(self, frames: Iterable[Frame]) -> int:
        """How many cycles the controller answers on receiving these frames (in the order sent)."""
        served = 0
        for frame in frames:
            try:
                message = self._codec.decode(frame.arbitration_id, frame.data)
            except FrameError:
                continue  # refused by the controller's decoder too (CRC, range)
            if isinstance(message, Sync):
                check = self._sync.check(message.cycle % SYNC_MODULUS)
                if check.status is E2EStatus.REPEATED or check.status is E2EStatus.REORDERED:
                    continue  # already answered, or overtaken by a later one (given up)
                self._pending = check.cycle
            elif isinstance(message, DriveStatus):
                if message.state is DriveState.NOT_CONFIGURED and message.node_id in self._index:
                    self.config_replies += 1  # a rebooted drive: the controller configures it again
                continue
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


class FeedbackSetView:
    """:class:`ControllerView` for the profiles without counters or a Sync from the drives (odrive,
    cia402): their controller side answers once it holds one frame of every feedback slot, then
    starts again (``slot_of``: the id's slot, None for other frames), with ``answer_frames(a)``
    frames for its answer number ``a`` (a command per drive; the cia402 master's SYNC too, and its
    heartbeat every so many answers)."""

    def __init__(
        self, slot_of: Callable[[int], int | None], slots: int, answer_frames: Callable[[int], int]
    ) -> None:
        self._slot_of = slot_of
        self._slots = slots
        self._answer_frames = answer_frames
        self._have = [False] * slots
        self._answers = 0

    def frames_answered(self, frames: Iterable[Frame]) -> int:
        """How many frames the controller sends back on receiving these (in the order sent)."""
        answered = 0
        for frame in frames:
            slot = self._slot_of(frame.arbitration_id)
            if slot is None:
                continue
            self._have[slot] = True
            if all(self._have):
                answered += self._answer_frames(self._answers)
                self._answers += 1
                self._have = [False] * self._slots
        return answered
