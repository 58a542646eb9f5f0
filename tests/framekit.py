"""Test helper: input frames built with cantools encode and the library E2E CRC (independent of the codec).

``InputFrames`` keeps one COUNTER per message, so a sequence of ``frame(...)`` calls is a valid stream; the
``*_raw`` variants let tests break one thing at a time (CRC, counter, DLC, raw value).
"""
from __future__ import annotations

import math

import cantools
from cantools.autosar.end_to_end import compute_profile2_crc

from estimator.dbc import ESTIMATOR_DBC, VEHICLE_DBC

VEHICLE = cantools.database.load_file(str(VEHICLE_DBC))
ESTIMATOR = cantools.database.load_file(str(ESTIMATOR_DBC))
INPUT_NAMES = ("MOTOR_FL", "MOTOR_FR", "MOTOR_RL", "MOTOR_RR", "TIRE_FL", "TIRE_FR", "TIRE_RL", "TIRE_RR",
               "STEERING", "IMU")
ID = {name: VEHICLE.get_message_by_name(name).frame_id for name in INPUT_NAMES}
OUTPUT_ID = {m.name: m.frame_id for m in ESTIMATOR.messages}


def with_crc(frame_id: int, payload: bytes) -> bytes:
    data = bytearray(payload)
    data[0] = compute_profile2_crc(bytes(data), frame_id & 0xFF)
    return bytes(data)


def straight_values(speed_mps: float = 20.0, wheel_radius_m: float = 0.30, load_n: float = 2800.0) -> dict:
    """Physical values (DBC units) of steady straight driving."""
    omega = speed_mps / wheel_radius_m
    values = {}
    for wheel in ("FL", "FR", "RL", "RR"):
        values[f"MOTOR_{wheel}"] = {"MOTOR_TORQUE": 30.0, "MOTOR_CURRENT": 20.0, "WHEEL_SPEED": omega}
        values[f"TIRE_{wheel}"] = {"FY": 0.0, "FZ": load_n}
    values["STEERING"] = {"STEER_WHEEL_ANGLE": 0.0}
    values["IMU"] = {"YAW_RATE": 0.0, "LAT_ACCEL": 0.0, "LONG_ACCEL": 0.0}
    return values


def cornering_values(speed_mps: float, steer_deg: float, time_s: float, *, front_stiffness=30000.0,
                     rear_stiffness=35000.0, mass=1159.0, lf=1.04, lr=1.56, ratio=16.0,
                     yaw_inertia=1750.0) -> dict:
    """Steady-state linear bicycle model values (DBC units) for a sinusoidal steer; consistent forces."""
    omega = 2 * math.pi * 0.5
    delta = math.radians(steer_deg) * math.sin(omega * time_s) / ratio
    delta_rate = math.radians(steer_deg) * omega * math.cos(omega * time_s) / ratio
    length = lf + lr
    understeer = mass * (lr * rear_stiffness - lf * front_stiffness) / (2 * front_stiffness * rear_stiffness * length)
    yaw_rate = speed_mps * delta / (length + understeer * speed_mps ** 2)
    yaw_accel = speed_mps * delta_rate / (length + understeer * speed_mps ** 2)
    ay = speed_mps * yaw_rate
    # both balances (1)/(2): F_f + F_r = m a_y and l_f F_f - l_r F_r = I_z d(gamma)/dt
    front_force = (mass * ay * lr + yaw_inertia * yaw_accel) / length  # axle force, + left
    rear_force = (mass * ay * lf - yaw_inertia * yaw_accel) / length
    values = straight_values(speed_mps)
    for wheel, force in (("FL", front_force / 2), ("FR", front_force / 2), ("RL", rear_force / 2),
                         ("RR", rear_force / 2)):
        values[f"TIRE_{wheel}"]["FY"] = force
    values["STEERING"]["STEER_WHEEL_ANGLE"] = math.degrees(delta * ratio)
    values["IMU"]["YAW_RATE"] = math.degrees(yaw_rate)
    values["IMU"]["LAT_ACCEL"] = ay
    return values


class InputFrames:
    """Valid input frames with per-message counters."""

    def __init__(self):
        self.counters = {name: 0 for name in INPUT_NAMES}

    def raw_payload(self, name: str, values: dict, counter: int | None = None) -> bytes:
        message = VEHICLE.get_message_by_name(name)
        if counter is None:
            counter = self.counters[name]
            self.counters[name] = (counter + 1) % 16
        payload = message.encode({"CHECKSUM": 0, "COUNTER": counter, **values}, scaling=True, strict=False)
        return with_crc(message.frame_id, payload)

    def frame(self, name: str, values: dict, counter: int | None = None) -> tuple[int, bytes]:
        return ID[name], self.raw_payload(name, values, counter)

    def all(self, values_by_message: dict) -> list[tuple[int, bytes]]:
        return [self.frame(name, values_by_message[name]) for name in INPUT_NAMES]


def decode_output(frame_id: int, data: bytes) -> dict:
    return ESTIMATOR.decode_message(frame_id, data, decode_choices=False)


def output_crc_ok(frame_id: int, data: bytes) -> bool:
    return data[0] == compute_profile2_crc(bytes(data), frame_id & 0xFF)
