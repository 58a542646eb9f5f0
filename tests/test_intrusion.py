"""Input-intrusion checks end to end: a simulated attacker's frames on python-can's virtual bus beside the car's, the
real daemon loop (tests/loopkit.py), and what goes out: EST_DIAG INTRUSION_MASK / INTRUSION_OUTPUT_MASK, the
flagged input timing out (its frames are not used), and the STATUS= words. The link passes the output IDs too
(monitor_ids), so that a foreign frame on an EST_* ID reaches the ingest."""
from __future__ import annotations

import can
import pytest

from estimator import config
from estimator.bus import CanLink
from estimator.codec import OUTPUT_MESSAGES, load_codec
from estimator.kernels.slots import IN
from framekit import OUTPUT_ID, cornering_values
from loopkit import VirtualCar, assert_healthy_outputs, bit, messages, status_of

CODEC = load_codec()
PAPER = config.default().with_mode("paper")  # every output needs the steering: a lost STEERING shows on all
RATE_CHECKED = PAPER.with_values("estimator", intrusion_rate_factor=1.5)  # the default, said explicitly
WARM = 150  # cycles of clean cornering first (all outputs valid by then)
ATTACK = range(WARM, WARM + 200)  # 2 s of attack
CYCLES = WARM + 200 + 250  # and 2.5 s after it


def _attacked_car(cfg, attack) -> tuple[VirtualCar, dict]:
    """A VirtualCar whose bus carries, in the ATTACK cycles, the frames attack(car, cycle) returns, sent before
    the car's own (from the car's node, so that the harness, which records what the daemon sends, does not
    receive them); returns the car and the STATUS= summaries seen at cycles WARM + 150 and at the end."""
    car = VirtualCar(cfg)
    channel = car.link.channel
    car.link.close()
    car.link = car.daemon.link = CanLink("virtual", channel, CODEC.input_ids, monitor_ids=CODEC.output_ids,
                                         clock=car.clock)
    car.link.open(required=True)
    clean = car.traffic
    summaries = {}

    def traffic(cycle, t):
        if cycle in (WARM + 150, CYCLES - 1):
            summaries[cycle] = car.estimator.summary()
        return (attack(car, cycle) if cycle in ATTACK else []) + clean(cycle, t)
    car.traffic = traffic
    return car, summaries


def _steering_copy(car, cycle) -> list[can.Message]:
    """The car's next STEERING frame, sent by the attacker first (its counter the one the car sends next)."""
    values = cornering_values(25.0, 40.0, cycle * car.cfg.period_s)["STEERING"]
    return messages([car.kit.frame("STEERING", values, counter=car.kit.counters["STEERING"])])


def _run(car) -> list:
    records = car.run(CYCLES)
    assert_healthy_outputs(records)
    return records


def _diag(record, signal: str) -> int:
    return int(record.decoded["EST_DIAG"][signal])


def _flagged_cycles(records, signal: str, mask: int) -> list[int]:
    return [k for k, r in enumerate(records) if _diag(r, signal) & mask]


def _assert_flag_stood_then_cleared(records, flagged: list[int], latest_rise: int):
    assert flagged, "never flagged"
    assert WARM <= flagged[0] <= latest_rise, flagged[0]
    assert flagged == list(range(flagged[0], flagged[-1] + 1))  # it stood until it cleared, once
    assert ATTACK.stop + 90 <= flagged[-1] <= ATTACK.stop + 160, flagged[-1]  # 1 s hold (+ the decay)
    assert all(_diag(r, "INTRUSION_MASK") == 0 for r in records[flagged[-1] + 1:])


def _assert_steering_not_used_while_flagged(records, flagged: list[int]):
    """The steering input holds and times out while flagged, so every output is invalid; back after."""
    during = records[flagged[0] + 5:flagged[-1]]
    held = {r.inputs[IN.STEER_WHEEL_ANGLE] for r in during}
    assert len(held) == 1, "the steering angle moved: its frames were used"
    assert all(status_of(r)["TIMEOUT_MASK"] & bit("STEERING") for r in during)
    assert all(r.decoded["EST_SIDESLIP"]["BETA_VALID"] == 0 for r in during)
    after = records[flagged[-1] + 5:]
    assert all(status_of(r)["TIMEOUT_MASK"] == 0 for r in after)
    assert len({r.inputs[IN.STEER_WHEEL_ANGLE] for r in after}) > 10  # used again
    assert all(_diag(r, "INTRUSION_MASK") == 0 and status_of(r)["TIMEOUT_MASK"] == 0 for r in records[:WARM])


def test_a_second_sender_doubling_an_input_rate_is_flagged_not_used_and_cleared():
    cfg = RATE_CHECKED.with_values("estimator", intrusion_interleaved_counters=0)  # the rate check alone
    car, summaries = _attacked_car(cfg, _steering_copy)  # every cycle: 2x the DBC rate of STEERING
    records = _run(car)
    flagged = _flagged_cycles(records, "INTRUSION_MASK", bit("STEERING"))
    # the measure, at 78 frames/s after the 1.5 s warm-up (still rising to 100), reaches 1.5x in 0.87 s
    _assert_flag_stood_then_cleared(records, flagged, latest_rise=WARM + 100)
    assert {_diag(r, "INTRUSION_MASK") for r in records} == {0, bit("STEERING")}
    _assert_steering_not_used_while_flagged(records, flagged)
    status = records[-1].status
    assert status["rate_detections"] > 0 and status["interleave_detections"] == 0
    assert status["intrusion_frames"] > 0
    assert "intrusion=STEERING" in summaries[WARM + 150].split()
    assert "intrusion=none" in summaries[CYCLES - 1].split()


def test_interleaved_counters_of_a_second_sender_are_flagged_not_used_and_cleared():
    def every_third_cycle(car, cycle):  # 1.33x the DBC rate: below the rate limit
        return _steering_copy(car, cycle) if cycle % 3 == 0 else []
    car, summaries = _attacked_car(RATE_CHECKED, every_third_cycle)
    records = _run(car)
    flagged = _flagged_cycles(records, "INTRUSION_MASK", bit("STEERING"))
    _assert_flag_stood_then_cleared(records, flagged, latest_rise=WARM + 60)  # 10 interleavings at 1 in 4 frames
    _assert_steering_not_used_while_flagged(records, flagged)
    status = records[-1].status
    assert status["interleave_detections"] > 0 and status["rate_detections"] == 0
    assert "intrusion=STEERING" in summaries[WARM + 150].split()


@pytest.mark.parametrize("output", ["EST_STATUS", "EST_STIFFNESS"])
def test_a_frame_on_an_output_id_is_flagged_and_cleared(output):
    def spoof(car, cycle):  # another node sending on the estimator's ID, 10 Hz
        return messages([(OUTPUT_ID[output], bytes(8))]) if cycle % 10 == 0 else []
    car, summaries = _attacked_car(PAPER, spoof)
    records = _run(car)
    k = OUTPUT_MESSAGES.index(output)
    flagged = _flagged_cycles(records, "INTRUSION_OUTPUT_MASK", 1 << k)
    assert flagged[0] == WARM and flagged == list(range(WARM, flagged[-1] + 1))
    assert ATTACK.stop - 10 + 95 <= flagged[-1] <= ATTACK.stop - 10 + 101  # 1 s after the last foreign frame
    assert {_diag(r, "INTRUSION_OUTPUT_MASK") for r in records} == {0, 1 << k}  # never our own frames
    assert all(_diag(r, "INTRUSION_MASK") == 0 for r in records)
    assert all(status_of(r)["TIMEOUT_MASK"] == 0 for r in records)  # no input is touched
    assert records[-1].status["foreign_output_frames"] == len(range(WARM, ATTACK.stop, 10))
    assert f"intrusion={output}" in summaries[WARM + 150].split()
    assert "intrusion=none" in summaries[CYCLES - 1].split()


def test_the_daemons_link_lets_the_output_ids_through():
    """`estimator run` builds its link with the EST_* IDs beside the inputs, so check (c) sees foreign frames."""
    from estimator.commands.run import build_link
    link = build_link(config.Config().with_values("can", interface="virtual", channel="intrusion-run"), CODEC)
    assert set(link.passed_ids) == set(CODEC.input_ids) | set(CODEC.output_ids)
