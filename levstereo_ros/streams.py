"""Per-camera packet bookkeeping of the fusion node (ROS-free): decoders, sequence gaps, time jumps, bad input.

:class:`PacketStream` turns the fields of one camera's EventPackets (see ``conversions.packet_fields``) into
decoded events in *sensor* time, using the core's decoders (``levstereo_core.codecs``), and says what went
wrong with each packet instead of raising:

- unknown encoding, impossible geometry, a size that does not match the camera info → the packet is refused;
- truncated payloads, unsupported evt3 words, events outside the sensor → decoded as far as possible (the
  decoders skip and count), reported;
- ``seq`` gaps (lost packets) are counted; ``seq`` going back with the stamp (a restarted driver) or the stamp
  jumping back by more than ``time_jump_threshold_ns`` (a looping bag, a clock reset) → a *reset*: fresh
  decoder, and the caller resets the histories;
- a change of encoding or size in a running stream gets a fresh decoder.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from levstereo_core.codecs import CodecError, UnknownEncodingError, make_decoder
from levstereo_core.events import Events

_STAT_PROBLEMS = (  # DecoderStats counter -> (problem key, text)
    ("trailing_bytes", "truncated_payload", "{n} trailing bytes of an incomplete word ignored"),
    ("unsupported_words", "unsupported_words", "{n} evt3 words with an unsupported type code skipped"),
    ("out_of_range", "out_of_range_events", "{n} events outside the {w}x{h} sensor dropped"),
)


@dataclass
class PacketOutcome:
    """What one packet gave: sensor-time events (possibly empty) and the problems seen."""

    events: Events
    accepted: bool = True  # False: the packet was refused entirely
    reset: bool = False  # time went backwards or the driver restarted: histories must be reset
    reset_reason: str = ""
    gap: int = 0  # packets missing before this one (seq gap)
    problems: list[tuple[str, str]] = field(default_factory=list)  # (counter key, human-readable reason)


class PacketStream:
    """One camera's packet stream. Not thread-safe: feed it from one callback group."""

    def __init__(self, name: str, *, time_jump_threshold_ns: int = 1_000_000_000):
        self.name = name
        self.time_jump_threshold_ns = int(time_jump_threshold_ns)
        self._decoder = None
        self._key: tuple | None = None
        self._last_seq: int | None = None
        self._last_stamp: int | None = None
        self.packets = 0
        self.events = 0
        self.last_stamp_ns: int | None = None

    def reset(self) -> None:
        """Forget decoder state, sequence and stamp history (the next packet starts a new stream)."""
        self._decoder = None
        self._key = None
        self._last_seq = None
        self._last_stamp = None

    def accept(self, fields, expected_size: tuple[int, int] | None = None) -> PacketOutcome:
        """Decode one packet (``conversions.PacketFields``); ``expected_size`` = (width, height) of the camera info."""
        out = PacketOutcome(events=Events.empty())
        w, h = int(fields.width), int(fields.height)
        stamp, seq = int(fields.stamp_ns), int(fields.seq)
        # Sequence and stamp bookkeeping first: a packet that is refused below still arrived (it is no gap).
        # Time going backwards / driver restart is detected before decoding so the fresh decoder gets this packet.
        if self._last_stamp is not None and stamp < self._last_stamp - self.time_jump_threshold_ns:
            out.reset, out.reset_reason = True, (f"{self.name}: packet stamp jumped back by "
                                                 f"{(self._last_stamp - stamp) / 1e9:.3f} s")
        elif self._last_seq is not None and seq < self._last_seq and self._last_stamp is not None \
                and stamp < self._last_stamp:
            out.reset, out.reset_reason = True, f"{self.name}: seq went back from {self._last_seq} to {seq} (restart)"
        if out.reset:
            self.reset()
        if self._last_seq is not None:
            if seq > self._last_seq + 1:
                out.gap = seq - self._last_seq - 1
                out.problems.append(("seq_gaps", f"{self.name}: {out.gap} packet(s) lost before seq {seq}"))
            elif seq <= self._last_seq:
                out.problems.append(("out_of_order_packets",
                                     f"{self.name}: seq {seq} after {self._last_seq} (duplicate or out of order)"))
        if self._last_seq is None or seq > self._last_seq:
            self._last_seq = seq
        self._last_stamp = stamp if self._last_stamp is None else max(self._last_stamp, stamp)
        self.last_stamp_ns = self._last_stamp
        if expected_size is not None and (w, h) != tuple(expected_size):
            out.accepted = False
            out.problems.append(("resolution_mismatch", f"{self.name}: packet is {w}x{h} but the camera info says "
                                                        f"{expected_size[0]}x{expected_size[1]}; packet dropped"))
            return out
        key = (fields.encoding, w, h)
        if key != self._key:
            try:
                decoder = make_decoder(fields.encoding, w, h)
            except UnknownEncodingError as exc:
                out.accepted = False
                out.problems.append(("unknown_encoding", f"{self.name}: {exc}; packet dropped"))
                return out
            except CodecError as exc:
                out.accepted = False
                out.problems.append(("bad_geometry", f"{self.name}: {exc}; packet dropped"))
                return out
            if self._key is not None:
                out.problems.append(("format_changes", f"{self.name}: stream changed from {self._key} to {key}"))
            self._decoder, self._key = decoder, key
        stats = self._decoder.stats
        before = {name: getattr(stats, name) for name, _, _ in _STAT_PROBLEMS}
        try:
            events = self._decoder.decode(fields.payload, fields.time_base)
        except CodecError as exc:  # decoders are non-strict; anything left is still a reason, not a crash
            out.accepted = False
            out.problems.append(("decode_errors", f"{self.name}: {exc}; packet dropped"))
            return out
        for name, problem, text in _STAT_PROBLEMS:
            n = getattr(stats, name) - before[name]
            if n:
                out.problems.append((problem, f"{self.name}: " + text.format(n=n, w=w, h=h)))
        out.events = events
        self.packets += 1
        self.events += len(events)
        return out
