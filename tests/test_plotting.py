"""Tests of mission_server/planning/plotting.py: one non-empty two-panel PNG per call."""

from __future__ import annotations

import numpy as np
import pytest

from mission_server.planning.plotting import default_obstacles, plot_plan
from mission_server.planning.scenario import load_scenario, resolve_scenario

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def straight_line(sc, start, end):
    t = sc.times
    s = np.linspace(0.0, 1.0, len(t))[:, None]
    return (1 - s) * np.asarray(start) + s * np.asarray(end), t


def read_png(path):
    import matplotlib.image

    assert path.read_bytes()[:8] == PNG_SIGNATURE
    return matplotlib.image.imread(path)


def test_plot_writes_a_two_panel_png(tmp_path):
    sc = load_scenario(resolve_scenario("ws1-quadrotor-phi1"))
    positions, times = straight_line(sc, [0.5, 0.5], [9.5, 9.5])
    out = plot_plan(sc, positions, times, tmp_path / "sub" / "plan.png", title="straight line")
    assert out == tmp_path / "sub" / "plan.png"
    assert out.stat().st_size > 20_000
    img = read_png(out)
    h, w = img.shape[:2]
    assert w > 1.5 * h  # two panels side by side
    rgb = img[..., :3]
    # both halves carry drawing (not blank), and the survey green and trajectory red are present
    for half in (rgb[:, : w // 2], rgb[:, w // 2 :]):
        assert half.std() > 0.05
    green = (rgb[..., 1] > rgb[..., 0] + 0.1) & (rgb[..., 1] > rgb[..., 2] + 0.1)
    red = (rgb[..., 0] > 0.7) & (rgb[..., 1] < 0.35) & (rgb[..., 2] < 0.35)
    assert green.sum() > 1000 and red.sum() > 200


def test_plot_car_with_headings_and_explicit_obstacles(tmp_path):
    sc = load_scenario(resolve_scenario("ws2-car-phi3"))
    positions, times = straight_line(sc, [5.0, 0.5], [9.0, 3.0])
    heading = np.full(len(times), np.arctan2(2.5, 4.0))
    out = plot_plan(sc, positions, times, tmp_path / "car.png", headings=heading,
                    obstacles={"O1", "O2", "O3", "O4", "M1"})
    read_png(out)
    assert out.stat().st_size > 20_000


@pytest.mark.filterwarnings("error::RuntimeWarning")  # the overflow of scaling to that padding
def test_plot_ignores_the_padding_of_ragged_faces(tmp_path, monkeypatch):
    """matplotlib pads the faces of a Poly3DCollection with unequal vertex counts (a prism's
    caps and sides) with np.empty, uninitialized memory; scaling the axes to it failed now and
    then ("Axis limits cannot be NaN or Inf", seen in CI). Here that padding is the largest
    floats of both signs every time, and the plot is still drawn."""
    from mpl_toolkits.mplot3d import art3d

    real_empty = np.empty

    def garbage_empty(shape, *args, **kwargs):
        out = real_empty(shape, *args, **kwargs)
        if out.dtype.kind == "f":  # the worst garbage: the largest floats of both signs
            big = np.finfo(out.dtype).max
            out.flat[::2], out.flat[1::2] = big, -big
        return out

    text = open(resolve_scenario("ws1-quadrotor-phi1")).read()
    square = "A: {polygon: [[1.0, 7.5], [2.5, 7.5], [2.5, 9.0], [1.0, 9.0]]}"
    assert square in text
    hexagon = "A: {polygon: [[1.5, 7.5], [2.5, 7.5], [3.0, 8.25], [2.5, 9.0], [1.5, 9.0], [1.0, 8.25]]}"
    (tmp_path / "hexagon.yaml").write_text(text.replace(square, hexagon))
    sc = load_scenario(str(tmp_path / "hexagon.yaml"))  # its prism: 6-vertex caps, 4-vertex sides
    positions, times = straight_line(sc, [0.5, 0.5], [9.5, 9.5])
    monkeypatch.setattr(art3d.np, "empty", garbage_empty)
    read_png(plot_plan(sc, positions, times, tmp_path / "hexagon.png"))


def test_plot_a_single_sample(tmp_path):
    sc = load_scenario(resolve_scenario("ws1-car-phi1"))
    out = plot_plan(sc, sc.initial_position[None, :], [0.0], tmp_path / "one.png")
    read_png(out)


def test_default_obstacles():
    sc = load_scenario(resolve_scenario("ws2-quadrotor-phi3"))
    assert default_obstacles(sc.regions) == {"O1", "O2", "O3", "O4", "M1"}


def test_plot_rejects_bad_input(tmp_path):
    sc = load_scenario(resolve_scenario("ws1-car-phi1"))
    positions, times = straight_line(sc, [0.5, 0.5], [9.5, 9.5])
    with pytest.raises(ValueError, match="times"):
        plot_plan(sc, positions, times[:-1], tmp_path / "x.png")
    with pytest.raises(ValueError, match="positions"):
        plot_plan(sc, positions[:, :1], times, tmp_path / "x.png")
    with pytest.raises(ValueError, match="headings"):
        plot_plan(sc, positions, times, tmp_path / "x.png", headings=[0.0])
    with pytest.raises(ValueError, match="Q"):
        plot_plan(sc, positions, times, tmp_path / "x.png", obstacles={"O1", "Q"})
    assert not (tmp_path / "x.png").exists()
