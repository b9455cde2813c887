"""The honest simulated benchmark: each effect of its captures is there, and it runs.

Every capture effect of :mod:`periscope.engine.sim.honest` is measured on
small grids (the CFA pattern of the mosaic, the quantization, the read
noise, the room light the cancellation leaves, the light from outside the
window, the sub-patch offset); the generator is deterministic in its seed;
the tune and report splits share nothing; and a ``--quick`` run through
the command line writes the documented JSON. No accuracy is asserted.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from periscope.engine.bench import honest as bh
from periscope.engine.errors import InputError
from periscope.engine.inverse.normal import background_model
from periscope.engine.model.ambient import ambient_pattern
from periscope.engine.model.transport import TransportModel
from periscope.engine.sim import honest as sh

from periscope.cli import main

POSITION = (0.45, 0.51, 0.22)


@pytest.fixture(scope="module")
def setup():
    """The quick nature2019 geometry: 24 x 24 wall, 8 x 9 scene, 3 samples per patch axis."""
    return bh.geometry_setup("nature2019", quick=True)


@pytest.fixture(scope="module")
def render():
    return sh.RenderModel()


def _uniform(setup, render, colour):
    rows, cols = sh.rendered_setup(setup, render).scene.shape
    return np.broadcast_to(np.asarray(colour, dtype=np.float64), (rows, cols, 3)).copy()


def test_rendered_grid_is_finer_and_wider(setup, render):
    fine = sh.rendered_setup(setup, render)
    er, ec = sh.margins(setup, render)
    rows, cols = setup.scene.shape
    assert (er, ec) == (math.ceil(0.2 * rows), math.ceil(0.2 * cols))
    assert fine.scene.shape == (3 * (rows + 2 * er), 3 * (cols + 2 * ec))
    w, h = setup.scene.patch_width, setup.scene.patch_height
    assert fine.scene.x_range == pytest.approx(
        (setup.scene.x_range[0] - ec * w, setup.scene.x_range[1] + ec * w)
    )
    assert fine.scene.z_range == pytest.approx(
        (setup.scene.z_range[0] - er * h, setup.scene.z_range[1] + er * h)
    )
    # k t > S samples per patch axis, none at the inversion's sample count
    assert 3 * fine.scene.subsamples > setup.scene.subsamples
    with pytest.raises(InputError, match="at least 3"):
        sh.rendered_setup(setup, dataclasses.replace(render, oversample=2))


def test_sites_are_the_transport_at_each_quarter_pixel(setup, render):
    """Strip by strip (tiny blocks here), each site equals A at its shifted wall."""
    rng = np.random.default_rng(3)
    fine = sh.rendered_setup(setup, render)
    scene = rng.uniform(0.1, 1.0, (*fine.scene.shape, 3))
    sites = sh.render_sites(setup, POSITION, [scene], render, block_bytes=50_000)[0]
    for dr, dc, c, site in sh.site_setups(fine):
        expected = TransportModel(site).matrix(POSITION) @ scene[:, :, c].reshape(-1)
        got = sites[dr::2, dc::2].reshape(-1)
        np.testing.assert_allclose(got, expected, rtol=2e-5, atol=1e-6 * expected.max())
    # the sites are not the pixel centres: the R and B sites see different light
    r, b = sh.site_setups(fine)[0][3], sh.site_setups(fine)[3][3]
    assert r.wall.x_range[0] < b.wall.x_range[0] and r.wall.z_range[0] > b.wall.z_range[0]


def test_scene_offset_is_sub_patch_and_edges_leave_the_patch_lines(setup, render):
    offsets = set()
    for seed in range(6):
        rng = np.random.default_rng(seed)
        scene, (ox, oz) = sh.draw_offset_scene("bars", setup, render, rng)
        assert 0 <= ox < 1 and 0 <= oz < 1
        assert (ox * 12) == pytest.approx(round(ox * 12)) and (oz * 12) == pytest.approx(
            round(oz * 12)
        )
        offsets.add((ox, oz))
        # inside a patch the rendered scene is not constant (edges off the patch lines)
        k = render.oversample
        blocks = scene.reshape(scene.shape[0] // k, k, scene.shape[1] // k, k, 3)
        assert float(blocks.std(axis=(1, 3)).max()) > 0.05
        truth = sh.window_truth(scene, setup, render)
        er, ec = sh.margins(setup, render)
        inside = blocks[er : er + setup.scene.shape[0], :, ec : ec + setup.scene.shape[1]]
        np.testing.assert_allclose(truth, inside.mean(axis=(1, 3)))
    assert len(offsets) > 1


def test_light_from_outside_the_window_changes_the_capture(setup, render):
    scene, _ = sh.draw_offset_scene("blobs", setup, render, np.random.default_rng(0))
    inside = sh.dark_beyond_window(scene, setup, render)
    both = sh.render_sites(setup, POSITION, [scene, inside], render)
    assert np.linalg.norm(both[0] - both[1]) / np.linalg.norm(both[1]) > 0.05
    # and the truth does not see it
    np.testing.assert_array_equal(
        sh.window_truth(scene, setup, render), sh.window_truth(inside, setup, render)
    )


def test_room_light_is_curved_coloured_and_left_by_the_cancellation(setup):
    shape = setup.wall.shape
    plane = np.repeat(ambient_pattern(setup, (0.3, -0.2))[:, :, None], 3, axis=2)
    left_plane = background_model(plane.reshape(-1, 3), shape, difference=True)
    assert np.linalg.norm(left_plane) < 1e-9 * np.linalg.norm(plane)
    for seed in range(4):
        light = sh.RoomLight.draw(np.random.default_rng(seed))
        b = sh.room_light_planes(setup, light)
        d = background_model(b.reshape(-1, 3), shape, difference=False)
        left = background_model(b.reshape(-1, 3), shape, difference=True)
        # the plane projector alone leaves a few per cent of it; differencing, more
        assert np.linalg.norm(d) / np.linalg.norm(b - b.mean()) > 0.05
        assert np.linalg.norm(left) > 1e-3 * np.linalg.norm(b)
        # coloured: the channels are not proportional
        ratio = b[:, :, 0] / b[:, :, 2]
        assert ratio.std() / ratio.mean() > 0.01
    mosaic = sh.room_light_mosaic(setup, sh.RoomLight.draw(np.random.default_rng(0)), 2.0)
    assert mosaic.shape == (2 * shape[0], 2 * shape[1])
    assert mosaic.mean() == pytest.approx(0.2 * 2.0)


def test_mosaic_has_a_cfa_pattern_and_the_planes_do_not(setup, render):
    sites = sh.render_sites(setup, POSITION, [_uniform(setup, render, (0.9, 0.5, 0.2))], render)[0]
    sensor = sh.Sensor(photons=1e7)
    mosaic = sh.expose(sites, sensor, np.random.default_rng(0)).astype(np.float64) - sensor.black
    r, g1, g2, b = mosaic[0::2, 0::2], mosaic[0::2, 1::2], mosaic[1::2, 0::2], mosaic[1::2, 1::2]
    assert r.mean() / b.mean() == pytest.approx(0.9 / 0.2, rel=0.05)
    assert g1.mean() / g2.mean() == pytest.approx(1.0, rel=0.05)
    # a 2-pixel period in the mosaic: neighbours differ by far more than the light varies
    step = np.abs(np.diff(mosaic, axis=1)).mean() / mosaic.mean()
    planes, saturated = sh.demosaic(sh.expose(sites, sensor, np.random.default_rng(0)), sensor)
    smooth = np.abs(np.diff(planes, axis=1)).mean() / planes.mean()
    assert step > 0.5 and smooth < 0.1 * step
    assert saturated == 0.0
    np.testing.assert_array_equal(planes[:, :, 0], r)
    np.testing.assert_array_equal(planes[:, :, 1], 0.5 * (g1 + g2))


@pytest.mark.parametrize("bits,black", [(14, 512), (12, 128)])
def test_quantization_to_integer_data_numbers(bits, black):
    sensor = sh.Sensor(photons=1e5, bits=bits, black=black)
    signal = np.linspace(0.05, 1.0, 64 * 64).reshape(64, 64)
    dn = sh.expose(signal, sensor, np.random.default_rng(1))
    assert dn.dtype == np.uint16
    assert dn.max() <= 2**bits - 1 and dn.min() >= 0
    # the brightest site near 85 % of the range above black
    top = dn.reshape(-1)[-64:].astype(np.float64).mean()
    assert top == pytest.approx(black + 0.85 * (2**bits - 1 - black), rel=0.02)
    planes, _ = sh.demosaic(dn, sensor)
    assert np.all(planes[:, :, 0] == np.round(planes[:, :, 0]))
    assert np.all(2 * planes[:, :, 1] == np.round(2 * planes[:, :, 1]))


def test_shot_and_read_noise_add_as_the_docstring_says():
    """Dim sites (100 photo-electrons) beside one bright one: shot, read and rounding."""
    signal = np.full((256, 256), 1e-3)
    signal[0, 0] = 1.0
    for read in (3.0, 0.0):
        sensor = sh.Sensor(photons=1e5, bits=14, black=512, read_noise_dn=read)
        dn = sh.expose(signal, sensor, np.random.default_rng(2)).astype(np.float64)
        eps = sensor.electrons_per_dn
        expected = (100.0 + (read * eps) ** 2) / eps**2 + 1.0 / 12.0
        assert dn.reshape(-1)[1:].var() == pytest.approx(expected, rel=0.03)


def test_the_generator_is_deterministic_in_the_seed(setup):
    a = sh.simulate_honest(setup, "letters", POSITION, seed=7)
    b = sh.simulate_honest(setup, "letters", POSITION, seed=7)
    c = sh.simulate_honest(setup, "letters", POSITION, seed=8)
    np.testing.assert_array_equal(a.mosaic, b.mosaic)
    np.testing.assert_array_equal(a.planes, b.planes)
    assert a.offset == b.offset and a.room == b.room
    assert not np.array_equal(a.mosaic, c.mosaic) and a.room != c.room
    assert a.planes.shape == (*setup.wall.shape, 3) and a.truth.shape == (*setup.scene.shape, 3)
    assert 0.0 < a.room_residual < 1.0


def test_splits_share_no_seed_position_or_scene():
    tune, report = bh.honest_cases("tune"), bh.honest_cases("report")
    assert not {c.seed for c in tune} & {c.seed for c in report}
    assert not {c.position for c in tune} & {c.position for c in report}
    assert not {c.scene for c in tune} & {c.scene for c in report}
    for cases in (tune, report):
        assert len({c.seed for c in cases}) == len(cases)
        assert {c.geometry for c in cases} == set(bh.GEOMETRIES) and len(bh.GEOMETRIES) >= 2
        assert {c.photons for c in cases} == {1e6, 1e5}
        for g in bh.GEOMETRIES:
            setup = bh.geometry_setup(g)
            positions = {c.position for c in cases if c.geometry == g}
            assert len(positions) >= 3
            for p in positions:
                for v, (lo, hi) in zip(
                    p, (setup.search.x, setup.search.y, setup.search.z), strict=True
                ):
                    assert lo + 0.02 - 1e-9 <= v <= hi - 0.02 + 1e-9


def test_second_geometry_has_the_snlls_numbers():
    s = bh.geometry_setup("snlls-plate")
    assert s.wall.distance == 1.076 and s.wall.shape == (128, 128)
    assert s.wall.x_range == (0.808, 1.747) and s.wall.z_range == (0.05, 0.989)
    assert s.scene.shape == (32, 32) and s.scene.x_range == (0.0, 0.730839)
    assert s.emitter.falloff_vertical == 0 and s.emitter.falloff_horizontal == 0
    assert s.occluder.is_flat_plate


def test_case_selection():
    first = bh.select_cases("report", cases=3)
    assert len({c.position for c in first}) == 3  # positions vary fastest
    some = bh.select_cases("report", geometries=["snlls-plate"], photons=[1e5], scenes=["letters"])
    assert len(some) == 3 and all(c.geometry == "snlls-plate" and c.photons == 1e5 for c in some)
    for kwargs, message in (
        ({"scenes": ["bars"]}, "unknown scene"),
        ({"geometries": ["lab"]}, "unknown geometry"),
        ({"photons": [3e4]}, "levels"),
        ({"cases": 0}, "at least 1"),
    ):
        with pytest.raises(InputError, match=message):
            bh.select_cases("report", **kwargs)
    with pytest.raises(InputError, match="unknown split"):
        bh.honest_cases("all")


def test_summary_counts_the_targets():
    def case(geometry, photons, error, diff):
        p = (0.4, 0.5, 0.2)
        return bh.HonestCase(
            split="report",
            index=0,
            seed=0,
            geometry=geometry,
            scene="mushroom",
            photons=photons,
            bits=14,
            true_position=p,
            estimate=p,
            subspace_estimate=p,
            error_cm=error,
            error_axes_cm=(error, 0.0, 0.0),
            subspace_error_cm=error,
            psnr_est_db=20.0 + diff,
            psnr_true_db=20.0,
            psnr_diff_db=diff,
            correlation_est=0.9,
            correlation_true=0.9,
            lambda_est=[1e-3] * 3,
            lambda_true=[1e-3] * 3,
            chi2_nu_est=[1.0] * 3,
            chi2_nu_true=[1.0] * 3,
            offset_patches=(0.1, 0.2),
            room_residual=0.05,
            saturated=0.0,
            evaluations=10,
        )

    s = bh.summarize(
        [case("a", 1e6, 0.5, -0.2), case("b", 1e6, 1.5, -2.0), case("a", 1e5, 3.0, 0.0)]
    )
    assert s["within_1e6"] == 1 and s["cases_1e6"] == 2 and not s["errors_met_1e6"]
    assert s["within_gap"] == 2 and s["fraction_within_gap"] == pytest.approx(2 / 3)
    assert not s["gap_met"]
    assert bh.summarize([case("a", 1e6, 0.5, -0.2)])["errors_met_1e6"]


def test_cli_quick_run_writes_json_and_markdown(tmp_path, capsys):
    out, md = tmp_path / "honest.json", tmp_path / "honest.md"
    argv = ["bench", "honest", "--quick", "--cases", "1", "--json", str(out), "--markdown", str(md)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "err cm" in text and "report split" in text
    data = json.loads(out.read_text())
    assert data["benchmark"] == "honest" and data["split"] == "report" and data["quick"]
    assert not data["partial"] and data["machine"]["cpus"] >= 1
    (c,) = data["cases"]
    assert c["split"] == "report" and c["seed"] == bh.SEED_BASE["report"]
    for name in (
        "error_cm",
        "subspace_error_cm",
        "psnr_est_db",
        "psnr_true_db",
        "psnr_diff_db",
        "correlation_est",
        "correlation_true",
        "room_residual",
    ):
        assert math.isfinite(c[name]), name
    for name in ("error_axes_cm", "lambda_est", "lambda_true", "chi2_nu_est", "chi2_nu_true"):
        assert all(math.isfinite(v) for v in c[name]), name
    assert c["psnr_diff_db"] == pytest.approx(c["psnr_est_db"] - c["psnr_true_db"])
    for stage in ("render", "simulate", "localize", "reconstruct", "total", "true_job"):
        assert c["timings"][stage] >= 0, stage
    assert data["summary"]["cases_1e6"] == 1
    assert "honest simulated captures" in md.read_text()
    page = tmp_path / "page.md"
    assert main(["bench", "markdown", str(out), "--part", "accuracy", "--out", str(page)]) == 0
    assert "report split" in page.read_text()


def test_cli_inverts_with_the_scene_margin_it_is_given(tmp_path, capsys):
    """--scene-margin sets the inversion's [scene] margin (the capture is rendered as
    always): the JSON and the list of runs say so; a margin outside [0, 1] exits 2."""
    out = tmp_path / "honest.json"
    argv = ["bench", "honest", "--quick", "--cases", "1", "--scene-margin", "0.25"]
    assert main([*argv, "--json", str(out)]) == 0
    assert "scene margin 0.25" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["scene_margin"] == 0.25 and math.isfinite(data["cases"][0]["error_cm"])
    page = tmp_path / "page.md"
    assert main(["bench", "markdown", str(out), "--part", "accuracy", "--out", str(page)]) == 0
    assert "the inversion's scene margin 0.25" in page.read_text()
    assert main([*argv[:-1], "1.5"]) == 2
    assert "--scene-margin must be between 0 and 1" in capsys.readouterr().err
