import numpy as np

from racetrack_jax import load_track
from racetrack_jax.render import draw_heatmap, draw_trajectories, save_figure


def test_trajectory_and_heatmap_pngs(tmp_path):
    track = load_track("barto-small")
    run = np.array([[11, 5], [10, 5], [8, 6], [5, 8]])
    png = save_figure(draw_trajectories(track, [run], labels=["run"]), tmp_path / "run.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1000
    values = np.random.default_rng(0).random(track.shape)
    pdf = save_figure(draw_heatmap(track, values, title="GRP"), tmp_path / "heat.pdf")
    assert pdf.read_bytes()[:4] == b"%PDF"
    assert not list(tmp_path.glob(".*tmp*"))
