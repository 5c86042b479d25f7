"""The bench's ``--profile`` summary of an XLA CPU trace, on a hand-written trace."""

import pytest

from experiments.bench.profile import print_profile, summarise_trace


def _thunk(name, tid, ts, dur):
    return {"ph": "X", "name": name, "tid": tid, "ts": ts, "dur": dur}


# Two runtime threads (1 and 2) and the calling thread (9), times in microseconds:
# - two synchronous GEMMs on thread 1, each done as its event ends;
# - an Eigen product launched on thread 2 at 0 for 20 us, done at 400: its work is untraced;
# - a small copy on the calling thread;
# - wrappers and a loop's thunk that span other thunks, and a metadata event.
TRACE = [
    {"ph": "M", "name": "thread_name", "tid": 1, "args": {"name": "tf_XLAEigen/1"}},
    _thunk("ThunkExecutor::Execute", 1, 0, 500),
    _thunk("$api.py:1 __call__", 9, 0, 500),
    _thunk("while.4", 9, 0, 420),
    _thunk("ynn_fusion.1", 1, 0, 100),
    _thunk("end: ynn_fusion.1", 1, 100, 1),
    _thunk("dot_general.3", 2, 0, 20),
    _thunk("ynn_fusion.2", 1, 150, 200),
    _thunk("end: ynn_fusion.2", 1, 350, 1),
    _thunk("end: dot_general.3", 2, 400, 1),
    _thunk("end: while.4", 9, 420, 1),
    _thunk("copy.7", 9, 450, 2),
    _thunk("end: copy.7", 9, 452, 1),
]


def test_summary_separates_asynchronous_products_from_traced_work():
    summary = summarise_trace(TRACE)
    assert summary.threads == 2  # Thread 9's 2 us are under 5 % of thread 1's 300.
    assert summary.wall_ms == pytest.approx(0.453)  # 0 to the copy's completion at 453 us.
    assert summary.traced_ms == pytest.approx({"ynn_fusion": 0.3, "copy": 0.002})
    assert summary.launched_ms == pytest.approx({"dot_general": 0.4})
    assert summary.counts == {"ynn_fusion": 2, "dot_general": 1, "copy": 1}
    assert summary.untraced_ms() == pytest.approx(2 * 0.453 - 0.302)


def test_printed_profile_names_the_asynchronous_kind(capsys):
    print_profile("epoch", summarise_trace(TRACE), steps=1)
    out = capsys.readouterr().out
    assert "0.5 ms of wall time on 2 runtime threads" in out
    assert "ynn_fusion" in out
    assert "dot_general: 1 a step run asynchronously" in out
    assert "launch to done 0.40 ms each" in out
