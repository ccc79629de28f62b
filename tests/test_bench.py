"""The benches' own bookkeeping (not their timings): what ``bench/predictor_throughput.py`` attributes
to each stage of a call, read from a fake clock so the figures are exact."""

import types

import pytest
import torch
from helpers import load_file
from torch import nn


class _Clock:
    def __init__(self):
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now


class _Takes(nn.Module):
    """A module whose forward takes ``seconds`` on the clock."""

    def __init__(self, clock: _Clock, seconds: float):
        super().__init__()
        self.clock, self.seconds = clock, seconds

    def forward(self, x):
        self.clock.now += self.seconds
        return x


@pytest.fixture
def bench(monkeypatch):
    pt = load_file("bench/predictor_throughput.py")
    clock = _Clock()
    monkeypatch.setattr(pt, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))
    return pt, clock


def test_stage_timer_gives_each_stage_its_modules_and_the_rest_to_other(bench):
    pt, clock = bench
    a1, a2, b = _Takes(clock, 0.002), _Takes(clock, 0.003), _Takes(clock, 0.007)
    st = pt.StageTimer({"a": [a1, a2], "b": [b]})
    for glue in (0.001, 0.004, 0.001):
        with st.call() as marks:
            a1(0)
            clock.now += glue  # code between the modules
            b(a2(0))
            clock.now += 0.010
            marks["backward"] = 0.010  # a phase the caller times itself
    ms = st.medians()
    assert set(ms) == {"a", "b", "backward", "other", "total"}
    assert ms["a"] == pytest.approx(5.0) and ms["b"] == pytest.approx(7.0) and ms["backward"] == pytest.approx(10.0)
    assert ms["other"] == pytest.approx(1.0) and ms["total"] == pytest.approx(23.0)
    # a stage whose module did not run in a call counts 0 there
    with st.call():
        b(0)
    assert st.samples["a"][-1] == 0.0 and st.samples["b"][-1] == pytest.approx(0.007)


def test_stage_timer_finds_the_stages_each_model_has(bench):
    pt, _clock = bench
    from predictor.registry import build_model

    jam = pt.stage_timer(build_model("mha-jam", {}))
    assert jam.names == ["backbone", "encoder", "attention", "classifier", "decoder"]
    assert pt.stage_timer(build_model("mtp", {})).names == ["backbone"]  # MTP's head is "other"
    sam = build_model("mha-sam", {})
    st = pt.stage_timer(sam)
    with st.call():
        sam(pt.synthetic_batch(2, 100, 100))
    assert all(len(v) == 1 for v in st.samples.values())


def test_the_timed_training_step_reports_its_phases(bench):
    pt, _clock = bench
    torch.manual_seed(0)
    step, st = pt.train_step("mtp", {}, pt.synthetic_batch(2, 100, 100), bf16=False, timer=True)
    step()
    assert set(st.samples) == {"backbone", "loss", "backward", "clip_and_adam", "other", "total"}
