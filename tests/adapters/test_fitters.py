import json
import subprocess
import sys

import numpy as np
import pytest

from service.adapters.fitters import get_fitters, measure, open3d_fitter, pyransac3d_fitter
from service.adapters.images import write_label_png
from service.adapters.ply import write_ply
from service.core.plane import FitFailure, PlaneFit
from tests.adapters._files import ROOT
from tests.core._synth import make_scan


def _noisy_plane(rng, n=2000):
    nrm = np.array([0.2, 0.1, 0.97])
    nrm /= np.linalg.norm(nrm)
    e1 = np.cross(nrm, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nrm, e1)
    uv = rng.uniform(-30, 30, (n, 2))
    p = uv[:, :1] * e1 + uv[:, 1:] * e2 + 450 * nrm + rng.normal(0, 0.5, (n, 1)) * nrm
    p[:100] += 30 * nrm  # outliers
    return p, nrm


@pytest.mark.parametrize("name", ["leafgrow", "pca", "open3d", "pyransac3d"])
def test_every_fitter_finds_the_plane(name):
    rng = np.random.default_rng(0)
    p, nrm = _noisy_plane(rng)
    fit = get_fitters()[name](p, threshold_mm=2.0, rng=rng)
    assert isinstance(fit, PlaneFit)
    tol = 3.0 if name == "pca" else 1.0  # pca is pulled by the outliers
    assert np.degrees(np.arccos(min(1, abs(fit.normal @ nrm)))) < tol
    if name != "pca":
        assert not fit.inliers[:100].any() and fit.inliers[100:].mean() > 0.95


@pytest.mark.parametrize("fitter", [open3d_fitter, pyransac3d_fitter])
def test_library_fitters_seeded_and_degenerate(fitter):
    p, _ = _noisy_plane(np.random.default_rng(1))
    a = fitter(p, threshold_mm=2.0, rng=np.random.default_rng(5))
    b = fitter(p, threshold_mm=2.0, rng=np.random.default_rng(5))
    # pyransac3d is bit-reproducible; Open3D's parallel RANSAC is not (thread scheduling), only close
    assert np.degrees(np.arccos(min(1.0, abs(a.normal @ b.normal)))) < 0.5
    if fitter is pyransac3d_fitter:
        assert np.array_equal(a.normal, b.normal)
    for bad in (
        np.zeros((2, 3)),
        np.c_[np.arange(20.0), np.arange(20.0), np.arange(20.0)],
        np.full((9, 3), np.nan),
    ):
        res = fitter(bad, threshold_mm=2.0, rng=np.random.default_rng(0))
        assert isinstance(res, FitFailure) and not res


@pytest.fixture(scope="module")
def small_scan():
    return make_scan(4, rng=np.random.default_rng(7), width=480, height=320)


def test_measure_all_methods(small_scan):
    cloud, labels = small_scan
    res = {
        m: measure(cloud, labels, method=m, seed=1)
        for m in ("leafgrow", "open3d", "pyransac3d", "paper", "pca")
    }
    for m, r in res.items():
        assert r.method == m and len(r.leaves) == 4 and all(lf.valid for lf in r.leaves), m
    # on these nearly flat leaflets every plane gives about the same size
    for m in res:
        for a, b in zip(res[m].leaves, res["leafgrow"].leaves, strict=True):
            assert abs(a.length_mm - b.length_mm) < 1.5 and abs(a.width_mm - b.width_mm) < 1.5
    with pytest.raises(ValueError):
        measure(cloud, labels, method="nope")


def _run_cli(args, tmp_path):
    code = (
        "import sys; from service.cli import main; rc = main(sys.argv[1:]); "
        "sys.stderr.write('TORCH_LOADED=%s\\n' % ('torch' in sys.modules)); raise SystemExit(rc)"
    )
    return subprocess.run(
        [sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )


def test_cli_measure_json_without_torch(tmp_path, small_scan):
    cloud, labels = small_scan
    ply = write_ply(
        tmp_path / "s.ply",
        cloud.xyz.reshape(-1, 3),
        comments=(f"width {cloud.width}", f"height {cloud.height}"),
    )
    write_label_png(tmp_path / "m.png", labels)
    r = _run_cli(
        ["measure", str(ply), "--masks", str(tmp_path / "m.png"), "--format", "json", "--seed", "1"], tmp_path
    )
    assert r.returncode == 0, r.stderr
    assert "TORCH_LOADED=False" in r.stderr
    d = json.loads(r.stdout)
    assert d["method"] == "leafgrow" and d["version"] and len(d["leaves"]) == 4
    assert {"label", "length_mm", "width_mm", "surface_length_mm", "area_mm2", "projected_area_mm2", "centroid_mm",
            "n_points", "inlier_ratio", "rms_mm", "length_sigma_mm", "width_sigma_mm", "flags"} <= set(d["leaves"][0])  # fmt: skip
    direct = measure(cloud, labels, seed=1)
    assert abs(d["leaves"][0]["length_mm"] - direct.leaves[0].length_mm) < 1e-3
    r = _run_cli(["measure", str(ply), "--masks", str(tmp_path / "m.png"), "--format", "csv"], tmp_path)
    assert r.returncode == 0 and r.stdout.splitlines()[0].startswith("file,label,length_mm")
    assert len(r.stdout.splitlines()) == 5


def test_cli_bad_input_exit_2_without_traceback(tmp_path, small_scan):
    cloud, labels = small_scan
    ply = write_ply(
        tmp_path / "s.ply",
        cloud.xyz.reshape(-1, 3),
        comments=(f"width {cloud.width}", f"height {cloud.height}"),
    )
    (tmp_path / "cut.ply").write_bytes(ply.read_bytes()[:5000])
    write_label_png(tmp_path / "small.png", labels[:100, :100])
    write_label_png(tmp_path / "m.png", labels)
    cases = [
        (["measure", str(tmp_path / "cut.ply"), "--masks", str(tmp_path / "m.png")], "declares"),
        (["measure", str(ply), "--masks", str(tmp_path / "small.png")], "masks: masks are 100x100"),
        (["measure", str(tmp_path / "missing.ply")], "cannot read"),
        (["measure", str(ply), "--detector-params", "{tip"], "--detector-params: not JSON"),
        (["measure", str(ply), "--detector-params", "[1]"], "give a JSON object"),
        (["measure", str(ply), "--detector-params", '{"tip_grow": true}'], "unknown classical detector parameter 'tip_grow'"),
        (["measure", str(ply), "--detector-params", '{"normal_jump_deg": "x"}'], "must be a number"),
        (["measure", str(ply), "--masks", str(tmp_path / "m.png"), "--detector-params", "{}"], "not with --masks"),
    ]
    for args, msg in cases:
        r = _run_cli(args, tmp_path)
        assert r.returncode == 2, (args, r.stderr)
        assert msg in r.stderr and "Traceback" not in r.stderr
