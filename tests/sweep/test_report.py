"""sweep.report: the figures and summary.md of a real (small) sweep's folder, and the
refusals of a bad --axes or a folder without sweep.json."""

import re

import numpy as np
import pytest

from bellowpair.model.errors import ParameterError
from bellowpair.sweep.engine import SPEC_FILE, read_results, run_sweep
from bellowpair.sweep.report import FIGURES, REPORT_DIR, write_report
from bellowpair.sweep.spec import load_spec

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

#: 18 points in 3 chunks: k_p and alpha reach both the settled and the unsettled region.
SPEC = """
[sweep]
sampling = "grid"
seed = 3
duration_s = 10.0
chunk_size = 6

[axes]
k_p = [0.5, 2.0, 8.0]
alpha = [2.0, 10.0, 30.0]
R_factor = [0.8, 1.2]
"""


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """A real sweep's results folder (the embedded engine, one process)."""
    base = tmp_path_factory.mktemp("sweep_report")
    spec_path = base / "spec.toml"
    spec_path.write_text(SPEC)
    out = base / "out"
    run_sweep(load_spec(spec_path), out, workers=1)
    return out


def _count(summary: str, label: str) -> int:
    m = re.search(rf"^\| {re.escape(label)} \| (\d+) \|", summary, re.MULTILINE)
    assert m is not None, f"no row {label!r} in summary.md"
    return int(m.group(1))


def _is_png(path) -> bool:
    return path.read_bytes()[:8] == PNG_MAGIC


@pytest.mark.slow
def test_the_report_holds_three_pngs_and_a_summary_of_the_rows_counts(sweep):
    written = write_report(sweep)
    assert [p.name for p in written] == list(FIGURES) + ["summary.md"]
    assert all(p.parent == sweep / REPORT_DIR for p in written)
    assert all(_is_png(p) for p in written[:3])
    table = read_results(sweep)
    settled = np.asarray(table.column("settled").to_numpy(zero_copy_only=False), dtype=bool)
    verified = np.asarray(table.column("verified").to_numpy(zero_copy_only=False), dtype=bool)
    assert table.num_rows == 18
    assert 0 < settled.sum() < 18  # the sweep reaches both regions: the counts mean something
    summary = written[3].read_text()
    assert _count(summary, "points") == table.num_rows
    assert _count(summary, "settled") == int(settled.sum())
    assert _count(summary, "verified") == int(verified.sum())
    assert _count(summary, "verified & settled") == int((settled & verified).sum())
    assert _count(summary, "verified & not settled") == int((verified & ~settled).sum())
    classes = ("verified & settled", "verified & not settled", "settled & not verified",
               "neither")
    assert sum(_count(summary, c) for c in classes) == table.num_rows
    sha = table.schema.metadata[b"bellowpair.sweep.spec_sha256"].decode()
    assert f"`{sha[:12]}`" in summary
    for name in FIGURES:
        assert f"]({name})" in summary


@pytest.mark.slow
def test_the_maps_go_over_the_axes_asked_for_into_the_folder_asked_for(sweep, tmp_path):
    out = tmp_path / "kp_R"
    written = write_report(sweep, out_dir=out, axes=("k_p", "R_factor"))
    assert [p.parent for p in written] == [out] * 4
    assert all(_is_png(p) for p in written[:3])
    assert "Maps over `k_p` and `R_factor`" in (out / "summary.md").read_text()


@pytest.mark.slow
def test_one_axis_draws_the_maps_in_one_dimension(sweep, tmp_path):
    written = write_report(sweep, out_dir=tmp_path, axes=("alpha",))
    assert [p.name for p in written] == list(FIGURES) + ["summary.md"]
    assert all(_is_png(p) for p in written[:3])
    assert "Maps over `alpha`;" in written[3].read_text()


@pytest.mark.slow
@pytest.mark.parametrize("axes, bad", [(("k_p", "nope"), "nope"), (("k_p", "k_p"), "k_p"),
                                       (("alpha", "k_p", "R_factor"), "3 names")])
def test_bad_axes_are_refused_naming_the_option_and_the_name(sweep, tmp_path, axes, bad):
    out = tmp_path / "never"
    with pytest.raises(ParameterError) as info:
        write_report(sweep, out_dir=out, axes=axes)
    message = str(info.value)
    assert message.startswith("sweep-report --axes = ")
    assert bad in message
    assert "k_p, alpha, R_factor" in message  # the numeric axes one may name
    assert not out.exists()  # refused before anything is drawn


def test_a_folder_without_sweep_json_is_refused_naming_the_folder(tmp_path):
    with pytest.raises(ParameterError) as info:
        write_report(tmp_path)
    assert str(tmp_path) in str(info.value)
    assert SPEC_FILE in str(info.value)
    assert not (tmp_path / REPORT_DIR).exists()


def test_an_unreadable_sweep_json_is_refused_naming_the_folder(tmp_path):
    (tmp_path / SPEC_FILE).write_text("{not json")
    with pytest.raises(ParameterError) as info:
        write_report(tmp_path)
    assert str(tmp_path) in str(info.value)
    assert "valid JSON" in str(info.value)
