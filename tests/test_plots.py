import matplotlib.pyplot as plt
import numpy as np

from experiments.demo import plots
from experiments.demo.plots import Panel, plot_curves


def test_curves_are_a_png_with_labelled_axes_reference_lines_and_whole_epochs(
    tmp_path, monkeypatch
):
    records = [{"epoch": e, "train_loss": 10.0**-e, "val_r1": e / 10} for e in range(1, 6)]
    seen = []
    original_close = plt.close

    def capture_then_close(figure):
        figure.canvas.draw()  # Tick positions are settled at drawing.
        seen.extend(axis for axis in figure.axes if axis.get_visible())
        original_close(figure)

    monkeypatch.setattr(plots.plt, "close", capture_then_close)
    path = tmp_path / "curves.png"
    plot_curves(
        [
            Panel("loss", records, ["train_loss"], "nats", log_y=True),
            Panel("r1", records, ["val_r1"], "recall", references={"chance": 0.01}),
        ],
        path,
    )
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [axis.get_yscale() for axis in seen] == ["log", "linear"]
    assert [axis.get_ylabel() for axis in seen] == ["nats", "recall"]
    legend = [text.get_text() for text in seen[1].get_legend().get_texts()]
    assert legend == ["val_r1", "chance"]
    chance = seen[1].get_lines()[-1]
    assert list(chance.get_ydata()) == [0.01, 0.01] and chance.get_linestyle() == "--"
    for axis in seen:
        ticks = np.asarray(axis.get_xticks())
        assert np.array_equal(ticks, np.round(ticks)), ticks


def test_sweep_png_names_each_trial_by_its_settings_and_labels_the_heat_map(tmp_path, monkeypatch):
    from experiments.sweep import plot as sweep_plot
    from experiments.sweep.plot import plot_sweep

    seen = []
    original_close = plt.close

    def capture_then_close(figure):
        figure.canvas.draw()
        seen.extend(figure.axes)
        original_close(figure)

    monkeypatch.setattr(sweep_plot.plt, "close", capture_then_close)
    rows, metrics = [], {}
    for number, (lr, width) in enumerate([(1e-3, 32), (3e-3, 32), (1e-3, 64), (3e-3, 64)]):
        name = f"t{number:03d}"
        rows.append({"trial": name, "lr": lr, "hidden_dim": width, "best_val_loss": 1.0 + number})
        # Trials 0 and 1 draw the very same curve: only their styles tell them apart.
        metrics[name] = [{"epoch": e, "val_loss": 5.0 - e + (number // 2)} for e in (1, 2, 3)]
    plot_sweep(tmp_path / "sweep.png", rows, ["lr", "hidden_dim"], metrics)
    curves, heat_map, colour_bar = seen
    legend = [text.get_text() for text in curves.get_legend().get_texts()]
    assert legend == [
        "lr=0.001, hidden_dim=32", "lr=0.003, hidden_dim=32",
        "lr=0.001, hidden_dim=64", "lr=0.003, hidden_dim=64",
    ]  # fmt: skip
    first, second = curves.get_lines()[:2]
    assert (first.get_linestyle(), first.get_marker()) != (
        second.get_linestyle(),
        second.get_marker(),
    )
    ticks = np.asarray(curves.get_xticks())
    assert np.array_equal(ticks, np.round(ticks))
    assert curves.get_ylabel() == "val_loss"
    assert colour_bar.get_ylabel() == "best_val_loss"
    cells = {text.get_text(): text.get_color() for text in heat_map.texts}
    assert cells == {"1": "black", "2": "black", "3": "white", "4": "white"}
