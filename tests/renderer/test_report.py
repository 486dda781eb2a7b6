"""bench/report.py: the tables of docs/performance.md are the numbers in bench/results, and the
committed page is up to date with the committed results."""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

import report  # noqa: E402  (bench/report.py)

RESULTS = ROOT / "bench" / "results"


def row(markdown: str, label: str) -> list[str]:
    """The cells after the label of the table row that starts with `label`."""
    [line] = [line for line in markdown.splitlines() if line.startswith(f"| {label} |")]
    return [cell.strip() for cell in line.strip("|").split("|")][1:]


@pytest.fixture
def results(tmp_path):
    """A results folder: the committed bench run with known figures, an older run (another
    folder) that lacks the wide BVH's figures, and the service's throughput."""
    run = json.loads((RESULTS / "performance.json").read_text())
    run["peer"].update(warpshade_s=1.5, warpshade_runs_s=[1.4, 1.5, 1.75], peer_s=4.0,
                       peer_runs_s=[3.9, 4.0, 4.25], ratio=0.376)
    run["rays"]["wide_primary_mrays_per_s"] = 6.789
    run["in_process"]["no_shadows_saving"] = -0.0371
    older = json.loads(json.dumps(run))
    del older["rays"]["wide_primary_mrays_per_s"]
    older["commit"] = "abc1234"
    (tmp_path / "older").mkdir()
    (tmp_path / "performance.json").write_text(json.dumps(run))
    (tmp_path / "older" / "performance.json").write_text(json.dumps(older))
    shutil.copy(RESULTS / "service_throughput.json", tmp_path)
    return tmp_path


def test_each_figure_is_the_results_files_one_column_per_run(results):
    text = report.generate(results)
    assert row(text, "figure") == ["`performance.json`", "`older/performance.json`"]
    assert row(text, "commit")[1] == "abc1234"
    assert row(text, "whole process: warpshade / peer")[0] == \
        "1.50 s (1.40–1.75) / 4.00 s (3.90–4.25): ratio **0.38**"
    assert row(text, "primary rays/s per core: 8-wide BVH") == ["6.79 M", report.NONE]
    assert row(text, "specialisation saving: no shadows") == ["-3.7%", "-3.7%"]
    # Kinds of result that are absent are left out.
    assert "### Other commits" not in text and "### Speed against accuracy" not in text


def test_the_service_table_is_the_throughput_runs():
    data = json.loads((RESULTS / "service_throughput.json").read_text())
    single, double = (r for r in data["runs"] if r["queue"] == "poll")
    text = report.service_table(data)
    cells = [line for line in text.splitlines() if line.startswith("| poll | 2 |")][0]
    gain = double["frames_per_minute"] / single["frames_per_minute"]
    assert f"| {double['frames_per_minute']:.0f} | {gain:.2f}× |" in cells
    assert " / ".join(str(w["frames"]) for w in double["workers"]) in cells


def test_only_the_marked_section_is_rewritten():
    doc = f"# Title\n\nprose\n\n{report.BEGIN}\n\nold table\n\n{report.END}\n\nmore prose\n"
    new = report.replace_section(doc, "new table")
    assert new == f"# Title\n\nprose\n\n{report.BEGIN}\n\nnew table\n\n{report.END}\n\nmore prose\n"
    assert report.replace_section(new, "new table") == new
    with pytest.raises(report.ReportError, match="section"):
        report.replace_section("# no markers\n", "table")


def test_a_results_file_not_as_the_benchmark_writes_it_is_named(results):
    run = json.loads((results / "performance.json").read_text())
    del run["peer"]
    (results / "performance.json").write_text(json.dumps(run))
    with pytest.raises(report.ReportError, match="performance.json"):
        report.generate(results)


def test_the_committed_page_has_the_committed_results_tables(capsys):
    assert report.main(["--check"]) == 0, capsys.readouterr().err
