"""World files: the documented TOML tables, the paper world, random arenas, errors naming file/line/field."""

import math

import numpy as np
import pytest

from sim.world.world import WorldError, load_world, paper_world, parse_world, random_world


def test_paper_world():
    w = load_world("paper")
    assert (w.width_m, w.height_m) == (4.0, 4.0)
    assert sorted((c.x, c.y, c.radius) for c in w.cylinders) == sorted(
        (sx * 0.6, sy * 0.6, 0.15) for sx in (1, -1) for sy in (1, -1)
    )
    assert w.segments.shape == (4, 4) and w.circles.shape == (4, 3)


def test_shipped_example_file_equals_builtin(tmp_path):
    from pathlib import Path

    import sim

    f = Path(sim.__file__).parent / "world" / "builtin" / "paper.toml"
    assert load_world(f).cylinders == paper_world().cylinders


def test_round_trip_toml(tmp_path):
    w = random_world(7)
    p = tmp_path / "w.toml"
    p.write_text(w.to_toml())
    w2 = load_world(p)
    assert w2.cylinders == w.cylinders and w2.boxes == w.boxes and w2.width_m == w.width_m


def test_box_geometry():
    w = parse_world("[room]\nwidth=4\nheight=4\n[[box]]\nx=1\ny=0\nwidth=0.4\nheight=0.2\nyaw=1.5707963267948966\n")
    assert w.segments.shape == (8, 4)
    assert w.clearance_m(1.0, 0.0) < 0  # inside the box
    assert w.clearance_m(1.0, 0.3) == pytest.approx(0.1, abs=1e-9)  # rotated: 0.2 tall along y -> 0.4 long


@pytest.mark.parametrize("seed", range(20))
def test_random_arenas_in_spec(seed):
    w = random_world(seed)
    assert 3.0 <= w.width_m <= 6.0 and 3.0 <= w.height_m <= 6.0
    assert 2 <= len(w.cylinders) + len(w.boxes) <= 8
    rng = np.random.default_rng(seed)
    x, y = w.sample_free_point(rng, 0.3)
    assert w.clearance_m(x, y) >= 0.3
    assert random_world(seed) == w  # seeded


@pytest.mark.parametrize(
    "text, line, words",
    [
        ("[room]\nwidth = 4\nheight = -1\n", 3, ["room.height", "> 0"]),
        ("[room]\nwidth = 4\nheight = 4\n\n[[cylinder]]\nx = 0\ny = 0\nradius = 'big'\n", 8,
         ["cylinder[0].radius", "number"]),
        ("[room]\nwidth = 4\nheight = 4\n[[cylinder]]\nx = 0\ny = 0\nradius = 0.1\n[[cylinder]]\nx = 9\ny = 0\n"
         "radius = 0.1\n", 9, ["cylinder[1].x", "outside"]),
        ("[room]\nwidth = 4\nheight = 4\n[[box]]\nx = 0\ny = 0\nwidth = 1\n", 4, ["box[0]", "height"]),
        ("[room]\nwidth = 4\nheight = 4\nhieght = 3\n", 4, ["room.hieght", "unknown field"]),
        ("[room]\nwidth = 4\nheight = 4\n[[cylindre]]\nx = 0\n", 4, ["cylindre", "unknown table"]),
        ("[room]\nwidth = = 4\n", 2, ["TOML syntax"]),
        ("[[cylinder]]\nx=0\ny=0\nradius=1\n", 1, ["[room]"]),
    ],
)
def test_malformed_file_names_file_line_field(tmp_path, text, line, words):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(WorldError) as e:
        load_world(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}:{line}:"), msg
    for w in words:
        assert w in msg, msg


def test_missing_file_and_bad_spec(tmp_path):
    with pytest.raises(WorldError, match="not found"):
        load_world(tmp_path / "nope.toml")
    with pytest.raises(WorldError, match="seed"):
        load_world("random:x")


def test_sample_free_pose_is_seeded():
    w = paper_world()
    a = w.sample_free_pose(np.random.default_rng(3), 0.4)
    b = w.sample_free_pose(np.random.default_rng(3), 0.4)
    assert a == b and -math.pi <= a[2] <= math.pi


def test_a_world_path_that_is_not_a_regular_file_is_refused_unread(tmp_path):
    # before: /dev/zero was read until memory ran out, and a FIFO blocked the open until a writer came
    import os

    with pytest.raises(WorldError, match=r"/dev/zero: cannot read world file: not a regular file \(a character dev"):
        load_world("/dev/zero")
    from tests.fifo import error_from_call_on_fifo

    fifo = tmp_path / "w.toml"
    os.mkfifo(fifo)
    e = error_from_call_on_fifo(lambda: load_world(fifo), fifo)
    assert isinstance(e, WorldError) and "not a regular file (a FIFO)" in str(e)
    with pytest.raises(WorldError, match="world file not found"):
        load_world(tmp_path / "absent.toml")


def test_a_world_file_over_the_size_limit_is_refused(tmp_path):
    from sim.world.world import MAX_WORLD_BYTES

    big = tmp_path / "big.toml"
    big.write_text("[room]\nwidth = 4.0\nheight = 4.0\n" + "# padding\n" * (MAX_WORLD_BYTES // 10))
    with pytest.raises(WorldError, match=r"larger than 4 MiB \(MAX_WORLD_BYTES\)"):
        load_world(big)
    (tmp_path / "bin.toml").write_bytes(b"[room]\nwidth = 4.0\n\xff\n")
    with pytest.raises(WorldError, match="not UTF-8 text"):
        load_world(tmp_path / "bin.toml")


def test_a_world_with_arrays_nested_too_deep_is_a_one_line_error():
    with pytest.raises(WorldError, match=r"w.toml:\?: TOML syntax error: RecursionError"):
        parse_world("[room]\nwidth = " + "[" * 2000 + "]" * 2000 + "\n", "w.toml")
