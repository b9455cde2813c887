"""The transport benchmark at a tiny size: structure and agreement, never speed."""

from __future__ import annotations

import json

import numpy as np
import pytest
from periscope.engine.bench.transport import TransportBench, bench_transport, compare
from periscope.engine.model.oracle import oracle_transport
from periscope.engine.model.setup import load_setup

from periscope.cli import main

WALL = (12, 12)
SCENE = (4, 5)
SUBSAMPLES = 3


@pytest.fixture(scope="module")
def tiny_setup():
    base = load_setup("nature2019")
    return base.with_wall_shape(WALL).with_scene_shape(SCENE).with_subsamples(SUBSAMPLES)


@pytest.mark.parametrize("visibility", ["rays", "area", "coverage"])
def test_bench_transport_structure_and_agreement(tiny_setup, visibility):
    calls: list[tuple[int, int]] = []
    r = bench_transport(
        tiny_setup,
        repeats=2,
        oracle_progress=lambda d, t: calls.append((d, t)),
        visibility=visibility,
    )
    assert isinstance(r, TransportBench)
    m, n, l_samples = WALL[0] * WALL[1], SCENE[0] * SCENE[1], SUBSAMPLES**2
    assert (r.m, r.n, r.l_samples) == (m, n, l_samples)
    assert r.rays == m * n * l_samples
    assert r.wall_shape == WALL and r.scene_shape == SCENE and r.subsamples == SUBSAMPLES
    assert r.triangles == tiny_setup.occluder.triangle_count
    assert r.position == tiny_setup.occluder.position
    assert len(r.kernel_runs_s) == 2
    assert r.kernel_s == pytest.approx(float(np.median(r.kernel_runs_s)))
    assert r.build_s >= 0 and r.warmup_s > 0 and r.kernel_s > 0
    assert r.rays_per_s == pytest.approx(r.rays / r.kernel_s)
    assert r.oracle_s is not None and r.oracle_s > 0
    assert r.ratio == pytest.approx(r.oracle_s / r.kernel_s)
    assert r.comparison is not None
    assert 0.0 <= r.comparison.max_rel_diff <= 1e-4
    assert r.comparison.entries_over_1e4 == 0
    assert 0 <= r.comparison.worst_entry[0] < m and 0 <= r.comparison.worst_entry[1] < n
    assert r.peak_rss_bytes >= r.peak_rss_kernel_bytes > 0
    assert r.visibility == visibility
    if visibility == "coverage":  # the sweep's work follows its events: no flop model
        assert r.flop_per_ray is None and r.gflops is None and r.peak_fraction is None
    else:
        prims = 4 * len(tiny_setup.occluder.rectangles(r.position)) if visibility == "area" else 0
        expected_flop = 5 + (prims if visibility == "area" else 6 * r.triangles)
        assert r.flop_per_ray == expected_flop
        assert r.gflops == pytest.approx(r.rays_per_s * expected_flop / 1e9)
        assert r.peak_fraction == pytest.approx(r.gflops / 160.0)
    if visibility == "rays":  # the ray oracle reports per patch, the area oracle per 64 rows
        assert calls == [(k, n) for k in range(1, n + 1)]
    else:
        assert calls[-1] == (m, m) and all(t == m for _, t in calls)

    data = json.loads(json.dumps(r.to_dict()))
    assert data["benchmark"] == "transport"
    assert data["rays"] == r.rays
    assert data["comparison"]["max_rel_diff"] == r.comparison.max_rel_diff


def test_bench_scaling_varies_one_factor_at_a_time(tiny_setup):
    from periscope.engine.bench.transport import bench_scaling

    r = bench_scaling(
        tiny_setup, walls=[(6, 6), WALL], scenes=[(2, 3)], subsamples=[2, SUBSAMPLES], repeats=1
    )
    assert (r.base.wall_shape, r.base.scene_shape, r.base.subsamples) == (WALL, SCENE, SUBSAMPLES)
    grids = [(p.wall_shape, p.scene_shape, p.subsamples) for p in r.points]
    assert grids == [((6, 6), SCENE, SUBSAMPLES), (WALL, (2, 3), SUBSAMPLES), (WALL, SCENE, 2)]
    for p in [r.base, *r.points]:
        assert p.rays == p.m * p.n * p.l_samples and p.kernel_s > 0 and p.setup_s > 0
    assert json.loads(json.dumps(r.to_dict()))["benchmark"] == "scaling"


def test_bench_transport_without_oracle(tiny_setup):
    r = bench_transport(tiny_setup, repeats=1, oracle=False)
    assert r.oracle_s is None and r.ratio is None and r.comparison is None
    assert len(r.kernel_runs_s) == 1


def test_oracle_progress_does_not_change_the_result(tiny_setup):
    pos = tiny_setup.occluder.position
    plain = oracle_transport(tiny_setup, pos)
    seen: list[int] = []
    observed = oracle_transport(tiny_setup, pos, progress=lambda d, t: seen.append(d))
    np.testing.assert_array_equal(plain, observed)
    assert seen[-1] == tiny_setup.scene.size


def test_compare_finds_the_worst_entry():
    oracle = np.array([[1.0, 2.0], [4.0, 0.5]])
    kernel = oracle.astype(np.float32).copy()
    kernel[1, 0] += np.float32(0.004)
    c = compare(kernel, oracle)
    assert c.worst_entry == (1, 0)
    assert c.max_rel_diff == pytest.approx(0.001, rel=1e-3)
    assert c.entries_over_1e4 == 1


def test_cli_bench_transport_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    argv = ["bench", "transport", "--wall", "8x8", "--scene", "3,4", "--subsamples", "2"]
    status = main([*argv, "--repeats", "1", "--json", str(out)])
    assert status == 0
    text = capsys.readouterr().out
    for label in ("kernel", "oracle", "ratio", "rays/s", "max rel diff", "peak memory"):
        assert label in text
    data = json.loads(out.read_text())
    assert (data["m"], data["n"], data["l_samples"]) == (64, 12, 4)
    assert data["comparison"]["max_rel_diff"] <= 1e-4
    assert data["peak_rss_bytes"] > 0


@pytest.mark.parametrize(
    "extra",
    [["--wall", "0,8"], ["--scene", "3"], ["--subsamples", "0"], ["--repeats", "0"]],
)
def test_cli_bench_transport_rejects_bad_sizes(extra, capsys):
    assert main(["bench", "transport", *extra]) == 2
    assert "error" in capsys.readouterr().err


def test_cli_bench_meshes_times_closed_spheres_and_their_soups(tmp_path, capsys):
    out, page = tmp_path / "meshes.json", tmp_path / "meshes.md"
    argv = ["bench", "meshes", "--triangles", "12,100", "--walls", "10", "--repeats", "1"]
    argv += ["--open-up-to", "50"]
    assert main([*argv, "--json", str(out), "--markdown", str(page)]) == 0
    assert "ns/pair" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["benchmark"] == "meshes"
    assert [p["triangles"] for p in data["points"]] == [12, 100]
    for p in data["points"]:
        assert p["wall_shape"] == [10, 10] and p["kernel_s"] > 0
        assert 0.005 < p["shadowed_fraction"] < 0.5  # the sphere casts a shadow
    small, large = data["points"]
    # the soup is timed only up to --open-up-to triangles
    assert small["open_kernel_s"] > 0 and large["open_kernel_s"] is None
    # the direct evaluation at peak: M*N*L*(5 + 6T) flop at 160 GFLOP/s
    rays = 100 * small["n"] * small["subsamples"] ** 2
    assert small["ray_casting_at_peak_s"] == pytest.approx(rays * (5 + 6 * 12) / 160e9)
    text = page.read_text()
    assert "mesh transport (coverage)" in text and "ray casting at peak" in text


@pytest.mark.parametrize("extra", [["--triangles", "12,x"], ["--walls", "0"]])
def test_cli_bench_meshes_rejects_bad_lists(extra, capsys):
    assert main(["bench", "meshes", *extra]) == 2
    assert "expected comma-separated positive integers" in capsys.readouterr().err


def test_mesh_table_derives_the_ray_casting_column_for_runs_that_lack_it() -> None:
    from periscope.engine.bench.meshes_table import mesh_tables
    from periscope.engine.bench.tables import tables_for

    point = {"triangles": 12, "wall_shape": [63, 63], "m": 3969, "n": 1044, "subsamples": 4}
    point |= {"setup_s": 0.5, "kernel_s": 0.01, "open_kernel_s": 0.2, "shadowed_fraction": 0.1}
    data = {"device": "cpu", "diameter": 0.077, "peak_rss_bytes": 0, "points": [point]}
    (table,) = mesh_tables(data)
    # 3969 * 1044 * 16 rays * 77 flop at 160 GFLOP/s = 0.0319 s, 3.2x the kernel
    assert table.rows[0][-1] == "0.0319 (3.2x)"
    # a run's notes (added to its file by hand) go under its tables
    (table,) = tables_for({**data, "benchmark": "meshes", "notes": ["a slow day"]})
    assert table.notes[-1] == "a slow day"


@pytest.mark.parametrize(
    ("extra", "message"),
    [(["--open-up-to", "-1"], "--open-up-to"), (["--peak-gflops", "0"], "--peak-gflops")],
)
def test_cli_bench_meshes_rejects_bad_options(extra, message, capsys):
    assert main(["bench", "meshes", *extra]) == 2
    assert message in capsys.readouterr().err
