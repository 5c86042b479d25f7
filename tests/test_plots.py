import matplotlib.pyplot as plt

from experiments.demo import plots
from experiments.demo.plots import plot_curves


def test_curves_are_a_png_with_log_panels(tmp_path, monkeypatch):
    records = [{"epoch": e, "train_loss": 10.0**-e, "val_r1": e / 10} for e in range(1, 6)]
    scales = []
    original_close = plt.close

    def capture_then_close(figure):
        scales.extend(axis.get_yscale() for axis in figure.axes if axis.get_visible())
        original_close(figure)

    monkeypatch.setattr(plots.plt, "close", capture_then_close)
    path = tmp_path / "curves.png"
    plot_curves([("loss", records, ["train_loss"], True), ("r1", records, ["val_r1"])], path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert scales == ["log", "linear"]
