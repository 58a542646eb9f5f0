"""Fault injection for the simulated ECUs, each scriptable by time.

A :class:`Fault` names an ECU by its DBC message name (``IMU``, ``TIRE_FL``, ... or ``*`` for all) and a
window [start_s, end_s) of sample time. Kinds:

==============  ======================================================================  ===============
kind            effect in the window                                                    parameters
==============  ======================================================================  ===============
drop            each frame lost with probability ``p`` (the counter still advances)     p=0.3
silence         the ECU sends nothing                                                   -
freeze          signal values held at their value at start_s (counter, CRC stay valid)  signal=all
stuck_counter   the E2E counter stops advancing                                         -
bad_crc         the CHECKSUM byte is corrupted (xor 0xFF)                               -
wrong_dlc       the frame is truncated to ``dlc`` bytes                                 dlc=6
bias            ``value`` added to a signal, in the DBC's physical unit                  signal, value
gain            a signal multiplied by ``value``                                        signal, value
flood           burst: the last frame repeated at ``rate_hz`` (babbling ECU)            rate_hz=2000
==============  ======================================================================  ===============

Text form (CLI ``--fault``): ``kind:ECU[:start-end][:key=value,...]``, e.g. ``bad_crc:IMU:2-3``,
``bias:IMU:5-:signal=YAW_RATE,value=0.5``, ``drop:TIRE_FL::p=0.5``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from .errors import FaultSpecError

KINDS = {
    "drop": {"p": 0.3},
    "silence": {},
    "freeze": {"signal": None},
    "stuck_counter": {},
    "bad_crc": {},
    "wrong_dlc": {"dlc": 6},
    "bias": {"signal": None, "value": 0.0},
    "gain": {"signal": None, "value": 1.0},
    "flood": {"rate_hz": 2000.0},
}


@dataclass(frozen=True)
class Fault:
    """One fault on one ECU (DBC message name or ``*``) during [start_s, end_s) [s]."""

    kind: str
    ecu: str
    start_s: float = 0.0
    end_s: float = math.inf
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise FaultSpecError(f"unknown fault kind {self.kind!r}; known: {', '.join(KINDS)}")
        unknown = set(self.params) - set(KINDS[self.kind])
        if unknown:
            raise FaultSpecError(f"fault {self.kind!r}: unknown parameter(s) {', '.join(sorted(unknown))}; "
                                 f"accepted: {', '.join(KINDS[self.kind]) or 'none'}")
        if not self.end_s > self.start_s:
            raise FaultSpecError(f"fault {self.kind!r} on {self.ecu}: end {self.end_s} <= start {self.start_s}")
        if self.kind in ("bias", "gain") and not self.params.get("signal"):
            raise FaultSpecError(f"fault {self.kind!r} on {self.ecu}: needs signal=NAME")
        if self.kind == "drop" and not 0.0 <= float(self.param("p")) <= 1.0:
            raise FaultSpecError(f"fault drop on {self.ecu}: p={self.param('p')!r} outside [0, 1]")
        if self.kind == "wrong_dlc" and not 0 <= int(self.param("dlc")) <= 8:
            raise FaultSpecError(f"fault wrong_dlc on {self.ecu}: dlc={self.param('dlc')!r} outside 0..8")
        if self.kind == "flood" and not float(self.param("rate_hz")) > 0:
            raise FaultSpecError(f"fault flood on {self.ecu}: rate_hz must be > 0")

    def param(self, key: str):
        return self.params.get(key, KINDS[self.kind][key])

    def applies_to(self, ecu: str) -> bool:
        return self.ecu in ("*", ecu)


def _number(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise FaultSpecError(f"fault spec: {what} {text!r} is not a number") from None


def parse_fault(spec: str) -> Fault:
    """Parse ``kind:ECU[:start-end][:key=value,...]`` into a :class:`Fault`."""
    parts = spec.strip().split(":")
    if len(parts) < 2 or len(parts) > 4 or not parts[0] or not parts[1]:
        raise FaultSpecError(f"fault spec {spec!r}: expected kind:ECU[:start-end][:key=value,...]")
    kind, ecu = parts[0], parts[1]
    start, end = 0.0, math.inf
    if len(parts) >= 3 and parts[2]:
        lo, sep, hi = parts[2].partition("-")
        if not sep:
            raise FaultSpecError(f"fault spec {spec!r}: window {parts[2]!r} must be start-end (end optional)")
        start = _number(lo, "start") if lo else 0.0
        end = _number(hi, "end") if hi else math.inf
    params: dict = {}
    if len(parts) == 4 and parts[3]:
        for item in parts[3].split(","):
            key, sep, value = item.partition("=")
            if not sep:
                raise FaultSpecError(f"fault spec {spec!r}: parameter {item!r} must be key=value")
            params[key.strip()] = value.strip() if key.strip() == "signal" else _number(value, key)
    return Fault(kind, ecu, start, end, params)


def as_fault(item) -> Fault:
    """Accept a Fault, a spec string, or a dict of Fault fields (extra keys become params)."""
    if isinstance(item, Fault):
        return item
    if isinstance(item, str):
        return parse_fault(item)
    if isinstance(item, dict):
        d = dict(item)
        try:
            kind, ecu = d.pop("kind"), d.pop("ecu")
        except KeyError as exc:
            raise FaultSpecError(f"fault dict {item!r}: missing key {exc}") from None
        start, end = float(d.pop("start_s", 0.0)), float(d.pop("end_s", math.inf))
        params = dict(d.pop("params", {}))
        params.update(d)
        return Fault(kind, ecu, start, end, params)
    raise FaultSpecError(f"cannot read a fault from {item!r}")
