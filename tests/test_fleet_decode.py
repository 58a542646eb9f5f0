"""The fleet's EST_* columns (fleet.decode_outputs, one jitted decode_kernel call) against cantools' decoding of
every payload, value for value and int / float as cantools gives them; the summary row's β percentiles and
fractions against numpy's own np.percentile and np.mean."""
from __future__ import annotations

from pathlib import Path

import cantools
import numpy as np
import pytest

from estimator import config, fleet
from estimator.dbc import ESTIMATOR_DBC
from estimator.errors import EstimatorError
from estimator.kernels.slots import OUT
from estimator.replay import replay

DATA = Path(__file__).resolve().parent / "data"
MESSAGES = cantools.database.load_file(str(ESTIMATOR_DBC)).messages


@pytest.fixture(scope="module")
def replayed():
    return replay(DATA / "lane_change_60.log", config.default(), progress=False)


def assert_columns_equal_cantools(columns: dict[str, np.ndarray], out_ids: np.ndarray, out_data: np.ndarray) -> None:
    """Every signal of every message in every cycle, exactly as cantools decodes the payload (ints as ints)."""
    cycles = columns["t"].shape[0]
    ids = out_ids.reshape(cycles, -1)
    frames = out_data.reshape(cycles, ids.shape[1], 8)
    expected_names = ["t"]
    for message in MESSAGES:
        short = message.name.removeprefix("EST_").lower()
        payloads = frames[ids == message.frame_id]
        assert payloads.shape == (cycles, 8), message.name
        assert columns[f"{short}_payload"].dtype == np.uint8
        assert np.array_equal(columns[f"{short}_payload"], payloads), message.name
        decoded = [message.decode(bytes(p), decode_choices=False, scaling=True) for p in payloads]
        for signal in message.signals:
            key = f"{short}_{signal.name.lower()}"
            expected_names.append(key)
            values = [d[signal.name] for d in decoded]
            column = columns[key]
            assert column.dtype == (np.int64 if all(isinstance(v, int) for v in values) else np.float64), key
            assert column.tolist() == values, key
        expected_names.append(f"{short}_payload")
    assert list(columns) == expected_names


def test_a_replayed_logs_columns_equal_cantools(replayed):
    columns = fleet.decode_outputs(replayed.cycle_times, replayed.out_ids, replayed.out_data)
    assert columns["t"].tolist() == replayed.cycle_times.tolist()
    assert_columns_equal_cantools(columns, replayed.out_ids, replayed.out_data)
    assert len(set(columns["sideslip_beta"].tolist())) > 100  # not constant


def test_random_payloads_in_another_frame_order_equal_cantools():
    """Every bit pattern's decoding (sign bits set, all-ones fields), the four messages in a shuffled order."""
    rng = np.random.default_rng(13)
    cycles = 500
    order = np.array([m.frame_id for m in MESSAGES])[[2, 0, 3, 1]]
    out_ids = np.tile(order, cycles).astype(np.int64)
    out_data = rng.integers(0, 256, (cycles * order.size, 8), dtype=np.uint8)
    out_data[:8] = 0xFF
    columns = fleet.decode_outputs(np.arange(cycles) * 0.01, out_ids, out_data)
    assert_columns_equal_cantools(columns, out_ids, out_data)
    assert columns["sideslip_beta"].min() < 0  # signed values decoded


def test_a_cycle_without_one_of_the_messages_is_an_error(replayed):
    out_ids = replayed.out_ids.copy()
    out_ids[4 * 10 + 1] = 0x7FF  # cycle 10's second output frame
    second = int(replayed.out_ids[1])
    name = next(m.name for m in MESSAGES if m.frame_id == second)
    with pytest.raises(EstimatorError, match=f"{name} \\(0x{second:03X}\\) is not in every cycle"):
        fleet.decode_outputs(replayed.cycle_times, out_ids, replayed.out_data)
    with pytest.raises(EstimatorError, match="is not in every cycle"):
        fleet.decode_outputs(np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 8), dtype=np.uint8))


def test_frames_that_do_not_fit_the_cycles_are_errors(replayed):
    """A message twice in a cycle, a frame count that is not the same per cycle, and payloads that are not 8 bytes
    per frame are each an error naming what is wrong, never a read past the payload buffer."""
    ids, data, times = replayed.out_ids, replayed.out_data.reshape(-1, 8), replayed.cycle_times
    twice = ids.copy()
    twice[1] = ids[0]  # cycle 0 carries its first message twice, its second not at all
    with pytest.raises(EstimatorError, match="is not in every cycle"):
        fleet.decode_outputs(times, twice, data)
    with pytest.raises(EstimatorError, match="not the same number per cycle"):
        fleet.decode_outputs(times, ids[:-1], data[:-1])
    for payloads in (data[:-1], data[:, :4], data.astype(np.int64)):
        with pytest.raises(EstimatorError, match="output payloads"):
            fleet.decode_outputs(times, ids, payloads)


def test_summary_percentiles_and_fractions_equal_numpys(replayed):
    job = fleet.LogJob(str(DATA / "lane_change_60.log"), "lane_change_60.log", "car", config.default(), None)
    columns = fleet.decode_outputs(replayed.cycle_times, replayed.out_ids, replayed.out_data)
    row = fleet.summarize(job, replayed, columns, None, None)
    outputs = replayed.outputs
    beta_valid = outputs[:, OUT.BETA_VALID] > 0.5
    beta_deg = np.degrees(outputs[beta_valid, OUT.BETA])
    for p in fleet.BETA_PERCENTILES:
        assert row[f"beta_p{p}_deg"] == round(float(np.percentile(beta_deg, p)), 4)
    assert row["abs_beta_p99_deg"] == round(float(np.percentile(np.abs(beta_deg), 99)), 4)
    for key, slot in (("converged_fraction", OUT.CONVERGED), ("cf_valid_fraction", OUT.CF_VALID),
                      ("cr_valid_fraction", OUT.CR_VALID), ("beta_valid_fraction", OUT.BETA_VALID)):
        assert row[key] == round(float(np.mean(outputs[:, slot] > 0.5)), 4), key
    assert 0 < row["beta_valid_fraction"] <= 1 and row["beta_p5_deg"] < row["beta_p95_deg"]
