"""Fault injection for the simulated ECUs, each scriptable by time.

A :class:`Fault` names an ECU by its DBC message name (``IMU``, ``TIRE_FL``, ...), or a shell-style pattern
of names (``*`` all, ``TIRE_*`` every hub, ``TIRE_F?`` the front axle's two), and a window [start_s, end_s)
of sample time. Kinds:

==============  ======================================================================  ===============
kind            effect in the window                                                    parameters
==============  ======================================================================  ===============
drop            each frame lost with probability ``p`` (the counter still advances)     p=0.3
silence         the ECU sends nothing                                                   -
freeze          signal values held at their value at start_s, or at ``value`` (counter  signal=all,
                and CRC stay valid: a stuck sensor on a live ECU)                       value=held
stuck_counter   the E2E counter stops advancing                                         -
bad_crc         the CHECKSUM byte is corrupted (xor 0xFF)                               -
wrong_dlc       the frame is truncated to ``dlc`` bytes                                 dlc=6
bias            ``value`` added to a signal, in the DBC's physical unit                  signal, value
gain            a signal multiplied by ``value``                                        signal, value
drift           ``value`` x (t - start_s) added to a signal (value per second)          signal, value
delay           each frame carries the value sampled ``cycles`` of its cycles earlier   cycles=1
flood           burst: the last frame repeated at ``rate_hz`` (babbling ECU)            rate_hz=2000
==============  ======================================================================  ===============

Text form (CLI ``--fault``): ``kind:ECU[:start-end][:key=value,...]``, e.g. ``bad_crc:IMU:2-3``,
``bias:IMU:5-:signal=YAW_RATE,value=0.5``, ``drop:TIRE_FL::p=0.5``.

Hub (TIRE_*) faults, per tire with a window: silent ``silence:TIRE_FL:2-4``; stuck value with a live counter
``freeze:TIRE_FL:2-4:signal=FY`` (or ``...:signal=FY,value=0``); gain error ``gain:TIRE_FL:2-4:signal=FY,
value=1.15``; offset ``bias:TIRE_FL:2-4:signal=FY,value=400`` (N); one tire disagreeing with its axle
partner: a gain or bias on that tire only (``gain:TIRE_RR:2-4:signal=FY,value=0.7``); a whole axle:
``silence:TIRE_F?:2-4``.
"""
from __future__ import annotations

import fnmatch
import math
from dataclasses import dataclass, field

from .errors import FaultSpecError

KINDS = {
    "drop": {"p": 0.3},
    "silence": {},
    "freeze": {"signal": None, "value": None},
    "stuck_counter": {},
    "bad_crc": {},
    "wrong_dlc": {"dlc": 6},
    "bias": {"signal": None, "value": 0.0},
    "gain": {"signal": None, "value": 1.0},
    "drift": {"signal": None, "value": 0.0},
    "delay": {"cycles": 1},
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
        if self.kind in ("bias", "gain", "drift") and not self.params.get("signal"):
            raise FaultSpecError(f"fault {self.kind!r} on {self.ecu}: needs signal=NAME")
        if self.kind == "drop" and not 0.0 <= float(self.param("p")) <= 1.0:
            raise FaultSpecError(f"fault drop on {self.ecu}: p={self.param('p')!r} outside [0, 1]")
        if self.kind == "wrong_dlc" and not 0 <= int(self.param("dlc")) <= 8:
            raise FaultSpecError(f"fault wrong_dlc on {self.ecu}: dlc={self.param('dlc')!r} outside 0..8")
        if self.kind == "delay" and not (float(self.param("cycles")) == int(self.param("cycles"))
                                         and 0 <= int(self.param("cycles")) <= 100):
            raise FaultSpecError(f"fault delay on {self.ecu}: cycles={self.param('cycles')!r} must be an integer "
                                 f"0..100")
        if self.kind == "flood" and not float(self.param("rate_hz")) > 0:
            raise FaultSpecError(f"fault flood on {self.ecu}: rate_hz must be > 0")

    def param(self, key: str):
        return self.params.get(key, KINDS[self.kind][key])

    def applies_to(self, ecu: str) -> bool:
        return self.ecu == ecu or fnmatch.fnmatchcase(ecu, self.ecu)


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
