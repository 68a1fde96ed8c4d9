"""Selecting a copy's frames from the recorder's columns while the raw save runs, and checking the
selection against the committed episode."""

from __future__ import annotations

import queue

import numpy as np
import pytest

from app.datasets.features import CAPTURE_TIME_KEY, EE_POS_KEY, STATE_KEY, build_features
from app.datasets.reader import read_episode
from app.recording.episode_columns import EpisodeColumns
from app.recording.recorder import OutcomeKind, RecorderThread
from app.standardize.copy import complete_pending
from app.standardize.selectors import EarlySelector, Selection, default_isr_selector, every_nth_selector

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

FPS = 30
T0_NS = 1_700_000_000_000_000_000


def frame(i: int, episode: int) -> dict:
    t = i / FPS
    return {
        STATE_KEY: np.array([episode, np.sin(t), 0, 0, 0, 0, 0.07 if (i // 40) % 2 else 0.0], dtype=np.float32),
        "action": np.array([episode, -i, 0, 0, 0, 0, 0.05], dtype=np.float32),
        EE_POS_KEY: np.array([0.3 + 0.1 * np.sin(t), 0.1 * np.cos(2 * t), 0.2 + 0.02 * i / FPS], dtype=np.float32),
        CAPTURE_TIME_KEY: np.array([T0_NS + i * 33_333_333 + (i % 3) * 1000, T0_NS], dtype=np.int64),
    }


def features() -> dict:
    return build_features((), 48, 64)  # no camera: this is about the numeric columns


def record(raw, lengths: list[int], on_saving) -> None:
    outcomes: queue.Queue = queue.Queue()
    recorder = RecorderThread(raw, fps=FPS, features=features(), robot_type="piper", vcodec="h264",
                              encoder_threads=1, crf=23, preset="ultrafast", gop=1, on_outcome=outcomes.put,
                              on_saving=on_saving, max_queued_frames=6000)
    recorder.start()
    try:
        for n, length in enumerate(lengths):
            recorder.begin("a task")
            for i in range(length):
                assert recorder.add(frame(i, n))
            recorder.end(save=True)
            outcome = outcomes.get(timeout=60)
            assert outcome.kind == OutcomeKind.SAVED, outcome.message
    finally:
        recorder.stop()


def test_the_recorder_hands_over_each_saved_episodes_columns_as_the_committed_episode_holds_them(tmp_path):
    raw = tmp_path / "raw"
    handed: list[tuple[int, dict]] = []
    record(raw, [150, 5000], lambda index, columns: handed.append((index, columns)))  # 5000: the buffers grow

    assert [index for index, _ in handed] == [0, 1]
    for index, columns in handed:
        committed = read_episode(raw, index).columns
        assert set(columns) == {STATE_KEY, "action", EE_POS_KEY, CAPTURE_TIME_KEY}
        for key, values in columns.items():
            assert values.dtype == committed[key].dtype and values.shape == committed[key].shape, key
            np.testing.assert_array_equal(values, committed[key])


def test_an_error_in_the_hand_over_costs_only_the_head_start(tmp_path):
    def broken(index, columns):
        raise RuntimeError("the worker's queue is gone")

    raw = tmp_path / "raw"
    record(raw, [60], broken)
    assert read_episode(raw, 0).length == 60


def test_a_failure_keeping_the_columns_costs_only_the_head_start(tmp_path, monkeypatch):
    real_add = EpisodeColumns.add

    def add(self, frame):
        if len(self) == 10:
            raise MemoryError("no room for the columns")
        real_add(self, frame)

    monkeypatch.setattr(EpisodeColumns, "add", add)
    handed: list[int] = []
    raw = tmp_path / "raw"
    record(raw, [60], lambda index, columns: handed.append(index))
    assert handed == []  # nothing half-kept is handed over
    assert read_episode(raw, 0).length == 60


class CountingSelector:
    """The ISR selector, counting its runs."""

    def __init__(self):
        self.inner = default_isr_selector()
        self.columns_read = self.inner.columns_read
        self.runs = 0

    def __call__(self, episode) -> Selection:
        self.runs += 1
        return self.inner(episode)


@pytest.fixture
def recorded(tmp_path):
    raw = tmp_path / "raw"
    handed: dict[int, dict] = {}
    record(raw, [300, 240], lambda index, columns: handed.__setitem__(index, columns))
    return raw, handed


def test_a_copy_selected_ahead_equals_one_selected_from_the_committed_episode(recorded, tmp_path):
    raw, handed = recorded
    counting = CountingSelector()
    early = EarlySelector(counting)
    for index, columns in handed.items():
        assert early.select_ahead(index, FPS, columns)
    assert counting.runs == 2

    ahead = complete_pending(raw, tmp_path / "isr-ahead", early)
    assert counting.runs == 2  # neither committed episode was selected again
    assert early.selected_early == {0, 1}
    fresh = complete_pending(raw, tmp_path / "isr-fresh", default_isr_selector())
    for a, b in zip(ahead, fresh, strict=True):
        np.testing.assert_array_equal(a.indices, b.indices)
        assert a.info == b.info
    assert 2 <= ahead[0].kept < 300


@pytest.mark.parametrize("change", ["a value", "a column missing", "the length", "the fps", "the index"])
def test_a_committed_episode_unlike_the_columns_handed_over_is_selected_again(recorded, change):
    raw, handed = recorded
    columns = {k: v.copy() for k, v in handed[0].items()}
    index, fps = 0, FPS
    if change == "a value":
        columns[EE_POS_KEY][100, 0] += 1e-3
    elif change == "a column missing":
        del columns[CAPTURE_TIME_KEY]  # its absence changes the times ISR uses
    elif change == "the length":
        columns = {k: v[:-1] for k, v in columns.items()}
    elif change == "the fps":
        fps = 15
    else:
        index = 1
    counting = CountingSelector()
    early = EarlySelector(counting)
    assert early.select_ahead(index, fps, columns)

    episode = read_episode(raw, 0)
    selection = early(episode)
    assert counting.runs == 2 and early.selected_early == set()
    np.testing.assert_array_equal(selection.indices, default_isr_selector()(episode).indices)


def test_a_selector_that_does_not_name_what_it_reads_is_never_run_ahead(recorded):
    raw, handed = recorded
    early = EarlySelector(every_nth_selector(3))
    assert not early.select_ahead(0, FPS, handed[0])
    assert len(early(read_episode(raw, 0)).indices) == 101  # every 3rd of 300, and the last


def test_a_selector_that_fails_on_the_columns_handed_over_runs_on_the_committed_episode(recorded):
    raw, handed = recorded
    counting = CountingSelector()
    early = EarlySelector(counting)
    assert not early.select_ahead(0, FPS, {CAPTURE_TIME_KEY: handed[0][CAPTURE_TIME_KEY]})  # no positions
    early(read_episode(raw, 0))
    assert counting.runs == 2 and early.selected_early == set()


def test_episode_columns_keep_the_numeric_features_in_the_datasets_shapes():
    feats = {**features(), "flag": {"dtype": "int64", "shape": (1,), "names": None},
             "note": {"dtype": "string", "shape": (1,), "names": None}}
    columns = EpisodeColumns(feats, initial_rows=2)
    for i in range(5):
        columns.add({**frame(i, 0), "flag": np.array([i]), "note": "x"})
    out = columns.columns()
    assert len(columns) == 5 and "note" not in out
    assert out["flag"].shape == (5,) and out["flag"].tolist() == [0, 1, 2, 3, 4]
    assert out[STATE_KEY].shape == (5, 7) and out[STATE_KEY].dtype == np.float32
    columns.clear()
    columns.add({**frame(9, 1), "flag": np.array([7]), "note": "y"})
    assert columns.columns()["flag"].tolist() == [7]
    assert out["flag"].tolist() == [0, 1, 2, 3, 4]  # handed-over columns are copies
