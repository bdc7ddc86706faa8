"""``leafgrow measure`` on the formats people have: the real TomatoPGT text export (metres, class 3 leaves,
one per instance), labelled PLYs, single-leaf files, and a folder with a bad file in it."""

from __future__ import annotations

import csv
import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.adapters.fitters import measure_points
from service.adapters.points import read_points
from service.synthetic.unorganized import write_labelled_ply

ROOT = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("LEAFGROW_SHARED_DATA", ROOT.parent / "shared" / "data" / "real"))
PGT = SHARED / "tomatopgt" / "BFS_05082025_annotated_ext.txt"
COLS = "x,y,z,r,g,b,class,instance"


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", "measure", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=180)  # fmt: skip


@pytest.fixture
def pgt() -> Path:
    if not PGT.is_file():
        if os.environ.get("CI") == "true":
            pytest.fail(f"shared real data missing at {PGT}")
        pytest.skip("shared real data not found")
    return PGT


def test_text_export_with_label_rule_measures_the_real_leaves(pgt):
    r = _cli(str(pgt), "--columns", COLS, "--label-from", "class=3:instance", "--units", "m", "--format", "csv")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    assert [row["label"] for row in rows] == ["1", "2"]
    t = read_points(pgt, units="m", columns=COLS, label_from="class=3:instance")
    direct = {lf.label: lf for lf in measure_points(t.xyz, t.labels).leaves}
    for row in rows:
        assert float(row["length_mm"]) == pytest.approx(direct[int(row["label"])].length_mm, abs=1e-6)
        assert row["input"] == "labelled-points" and row["file"] == str(pgt) and row["method"] == "leafgrow"
        assert float(row["length_sigma_mm"]) > 0
    # the same numbers with the units detected, and the table says so
    r2 = _cli(str(pgt), "--columns", COLS, "--label-from", "class=3:instance")
    assert r2.returncode == 0 and "units m (detected)" in r2.stdout


def test_folder_batch_keeps_good_rows_and_names_the_bad_file(tmp_path, pgt):
    t = read_points(pgt, units="m", columns=COLS, label_from="class=3:instance")
    scans = tmp_path / "scans"
    scans.mkdir()
    write_labelled_ply(scans / "a.ply", t.xyz, t.labels, t.rgb)
    write_labelled_ply(scans / "b.ply", t.xyz + 100.0, t.labels, None)
    (scans / "broken.pcd").write_text("# .PCD v0.7\nFIELDS x y z\n")
    (scans / "notes.md").write_text("not a cloud")  # not a point-cloud suffix: ignored
    r = _cli(str(scans), "--format", "csv", "--units", "mm")
    assert r.returncode == 2
    assert "broken.pcd" in r.stderr and "1 of 3 files" in r.stderr
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    assert sorted({Path(row["file"]).name for row in rows}) == ["a.ply", "b.ply"] and len(rows) == 4
    by_file = {(Path(row["file"]).name, row["label"]): float(row["length_mm"]) for row in rows}
    assert by_file[("a.ply", "1")] == pytest.approx(by_file[("b.ply", "1")], abs=0.01)  # moved, same leaf


def test_unlabelled_unorganized_cloud_says_what_is_needed(tmp_path):
    xyz = np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32)
    p = tmp_path / "bare.xyz"
    np.savetxt(p, xyz)
    r = _cli(str(p))
    assert r.returncode == 2
    assert "no per-point leaf labels" in r.stderr and "--camera" in r.stderr and "Traceback" not in r.stderr
    r = _cli(str(p), "--columns", "x,y,z,label,extra")
    assert r.returncode == 2 and "columns" in r.stderr


def test_single_leaf_files_are_one_leaf_each(tmp_path):
    """Single-leaf data sets (one segmented leaf per file, no labels): --label-from all."""
    folder = SHARED / "single_leaves" / "sugarbeet"
    if not folder.is_dir():
        if os.environ.get("CI") == "true":
            pytest.fail(f"shared real data missing at {folder}")
        pytest.skip("shared real data not found")
    r = _cli(str(folder), "--label-from", "all", "--format", "csv", "--quiet")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    assert len(rows) == len(list(folder.glob("*.txt"))) and {row["label"] for row in rows} == {"1"}
    for row in rows:  # sugar-beet leaves of a few cm, in mm
        assert 20.0 < float(row["length_mm"]) < 150.0 and float(row["width_mm"]) < float(row["length_mm"])
        assert float(row["surface_length_mm"]) >= float(row["length_mm"])
