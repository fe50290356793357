"""``dynoslam plot BAG``: a readable PNG and an animation of the sample bag and of a bag with forecasts."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
from bag_helpers import TICKS, write_episode_bag
from conftest import REPO
from PIL import Image

from dynoslam_experiments import bag_plot

SAMPLE_BAG = REPO / 'bags' / 'sample'


def plot_args(bag: Path, out: Path, animation: str = 'gif', max_frames: int = 10) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bag_plot.add_plot_arguments(parser)
    return parser.parse_args([str(bag), '--out', str(out), '--animation', animation, '--max-frames', str(max_frames)])


def assert_drawn(path: Path, min_bytes: int) -> np.ndarray:
    """The image exists, is not tiny and is not one flat colour; its first frame as an array."""
    assert path.is_file() and path.stat().st_size > min_bytes, path
    with Image.open(path) as image:
        pixels = np.asarray(image.convert('RGB'), dtype=float)
    assert pixels.std() > 10.0  # lines, patches, text: not a blank canvas
    return pixels


def test_sample_bag_gives_a_png_and_a_gif(tmp_path) -> None:
    result = bag_plot.run_plot(plot_args(SAMPLE_BAG, tmp_path))
    png = assert_drawn(Path(result['png']), 50_000)
    assert png.shape[:2] == (720, 1440)  # 12 x 6 inches at 120 dpi
    gif = Path(result['animation'])
    assert gif.suffix == '.gif'
    assert_drawn(gif, 20_000)
    with Image.open(gif) as animation:
        assert animation.n_frames == 7  # 21 ticks, every 3rd (at most 10 frames)
        animation.seek(animation.n_frames - 1)
        last = np.asarray(animation.convert('RGB'), dtype=float)
    with Image.open(gif) as animation:
        first = np.asarray(animation.convert('RGB'), dtype=float)
    assert np.abs(last - first).mean() > 0.1  # the agents moved


def test_a_bag_with_forecasts_commands_and_planner_status(tmp_path) -> None:
    bag = write_episode_bag(tmp_path / 'episode', with_status=True)
    result = bag_plot.run_plot(plot_args(bag, tmp_path / 'out', max_frames=TICKS))
    assert_drawn(Path(result['png']), 50_000)
    with Image.open(result['animation']) as animation:
        assert animation.n_frames == TICKS
    assert '/planner/status' in result['topics']


def test_mp4_without_ffmpeg_says_so_and_still_draws_the_png(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(bag_plot.shutil, 'which', lambda _: None)
    result = bag_plot.run_plot(plot_args(SAMPLE_BAG, tmp_path, animation='mp4'))
    assert result['animation'] is None and Path(result['png']).is_file()
    assert 'ffmpeg is not on PATH' in capsys.readouterr().err


def test_a_bag_without_ground_truth_is_refused(tmp_path) -> None:
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from std_msgs.msg import Int64

    from dynoslam_tools.bag import typestore_with

    writer = Writer(tmp_path / 'other', version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    connection = writer.add_connection('/n', 'std_msgs/msg/Int64', typestore=typestore_with(['std_msgs/msg/Int64']))
    writer.write(connection, 1, serialize_message(Int64(data=1)))
    writer.close()
    with pytest.raises(SystemExit, match='no ground_truth'):
        bag_plot.run_plot(plot_args(tmp_path / 'other', tmp_path))


def _panels(node: object) -> list[str]:
    """The panel ids of a Foxglove layout tree."""
    if isinstance(node, str):
        return [node]
    return _panels(node['first']) + _panels(node['second'])


def test_foxglove_layout_shows_only_fields_the_messages_have() -> None:
    import json
    import re

    layout = json.loads((REPO / 'docs' / 'foxglove_layout.json').read_text())
    panels = _panels(layout['layout'])
    assert set(panels) == set(layout['configById']) and any(p.startswith('3D!') for p in panels)
    status_fields = (REPO / 'src' / 'dynoslam_msgs' / 'msg' / 'PlannerStatus.msg').read_text()
    paths = [p['value'] for config in layout['configById'].values() for p in config.get('paths', [])]
    assert '/cmd_vel.linear.x' in paths and '/planner/status.forecast_age' in paths
    for path in paths:
        topic, field = path.split('.', 1)
        if topic == '/planner/status':
            assert re.search(rf'^\w+ {field}\b', status_fields, re.MULTILINE), path
    assert set(layout['configById']['3D!dynoslam']['topics']) >= {'/sim/markers', '/predictions/markers'}
