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
    run["peer"].update(mitsuba_s=3.0, mitsuba_runs_s=[2.9, 3.0, 3.5], mitsuba_ratio=0.5,
                       mitsuba_alpha_pixels_differing=12)
    run["rays"]["wide_primary_mrays_per_s"] = 6.789
    run["in_process"]["no_shadows_saving"] = -0.0371
    run["startup"] = {"warpshade_s": 0.375, "source": "warpshade's start-up"}
    run["rays_per_core"]["primary"].update(warpshade_mrays_per_s=6.0, single_ray_mrays_per_s=4.5,
                                           embree_mrays_per_s=7.5,
                                           mitsuba_mrays_per_s=5.0, ratio_to_embree=0.8,
                                           ratio_to_mitsuba=1.2)
    run["rays_per_core"]["shadow"].update(warpshade_mrays_per_s=12.0, single_ray_mrays_per_s=8.0,
                                          embree_mrays_per_s=6.0, mitsuba_mrays_per_s=10.0,
                                          ratio_to_embree=2.0, ratio_to_mitsuba=1.2)
    run["first_render"].update(stage="scenes/usd/cornell_box.usda", cold_s=4.5, warm_s=1.5,
                               ratio=3.0, cold_runs_s=[4.4, 4.5, 4.6],
                               warm_runs_s=[1.4, 1.5, 1.6])
    older = json.loads(json.dumps(run))
    del older["rays"]["wide_primary_mrays_per_s"]
    for key in ("mitsuba_s", "mitsuba_runs_s", "mitsuba_ratio"):
        del older["peer"][key]
    del older["first_render"]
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
    assert row(text, "primary rays/s per core: 8-wide BVH, one at a time") == ["6.79 M",
                                                                             report.NONE]
    assert row(text, "specialisation saving: no shadows") == ["-3.7%", "-3.7%"]
    assert row(text, "whole process: warpshade / Mitsuba 3") == [
        "1.50 s (1.40–1.75) / 3.00 s (2.90–3.50): ratio **0.50**", report.NONE]
    assert row(text, "alpha against Mitsuba's: pixels differing") == ["12", "12"]
    assert row(text, "first render: empty kernel cache / warm") == [
        "4.50 s (4.40–4.60) / 1.50 s (1.40–1.60): ratio **3.00** (`cornell_box.usda`)",
        report.NONE]
    # Kinds of result that are absent are left out.
    assert "### Other commits" not in text and "### Speed against accuracy" not in text


def test_the_readme_headline_is_the_top_level_run(results):
    text = report.readme_headline(results)
    assert row(text, "whole process against the Embree + NumPy peer") == \
        ["**0.38×** (1.50 s / 4.00 s)"]
    assert row(text, "whole process against Mitsuba 3 (`llvm_ad_rgb`, direct lighting)") == \
        ["**0.50×** (1.50 s / 3.00 s)"]
    assert row(text, "start-up: process start to the read (less the stage's open)")[0].startswith(
        "**0.38 s** of 1.50 s (read ")
    assert row(text, "primary rays per core against Embree / Mitsuba 3") == \
        ["**0.80× / 1.20×** (6.00 M/s in packets of 4×2; one at a time 4.50; Embree 7.50, "
         "Mitsuba 5.00)"]
    assert row(text, "shadow rays per core against Embree / Mitsuba 3") == \
        ["**2.00× / 1.20×** (12.00 M/s in packets of 4×2; one at a time 8.00; Embree 6.00, "
         "Mitsuba 10.00)"]
    assert row(text, "first render after install (empty kernel cache) against a warm one, "
                     "`cornell_box.usda`") == ["**3.00×** (4.50 s / 1.50 s)"]
    # A run from before the packets: the single-ray figure alone.
    run = json.loads((results / "performance.json").read_text())
    del run["rays_per_core"]["primary"]["single_ray_mrays_per_s"]
    (results / "performance.json").write_text(json.dumps(run))
    assert row(report.readme_headline(results),
               "primary rays per core against Embree / Mitsuba 3") == \
        ["**0.80× / 1.20×** (6.00 M/s; Embree 7.50, Mitsuba 5.00)"]
    # A top-level run of an older benchmark cannot give the headline: named, not guessed.
    del run["rays_per_core"]
    (results / "performance.json").write_text(json.dumps(run))
    with pytest.raises(report.ReportError, match="performance.json"):
        report.readme_headline(results)


def test_check_names_each_stale_document(results, tmp_path, capsys):
    doc, readme = tmp_path / "performance.md", tmp_path / "README.md"
    for path in (doc, readme):
        path.write_text(f"# {path.name}\n\n{report.BEGIN}\n\n{report.END}\n"
                        f"{report.README_BEGIN}\n\n{report.README_END}\n")
    argv = ["--results", str(results), "--doc", str(doc), "--readme", str(readme)]
    assert report.main([*argv, "--check"]) == 1
    assert str(doc) in capsys.readouterr().err
    assert report.main(argv) == 0
    assert report.main([*argv, "--check"]) == 0
    assert "whole process against Mitsuba 3" in readme.read_text()
    assert "### The bench stage" in doc.read_text()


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


def test_the_per_core_figures_are_the_rays_as_the_renderer_traces_them():
    """bench/performance.py's per-core figures: the packets' rates where bench/rays.py
    measured them (the renderer traces the bench stage's camera rays and shadow rays in
    packets), the single-ray rates beside them; a run from before the packets keeps the
    single-ray rates."""
    import performance  # bench/performance.py

    rays = {"wide_primary_mrays_per_s": 8.0, "embree_primary_mrays_per_s": 7.0,
            "wide_shadow_mrays_per_s": 9.0, "embree_shadow_mrays_per_s": 6.0,
            "wide_packets_primary_mrays_per_s": 12.0, "wide_shadow_packets_mrays_per_s": 15.0,
            "primary_rays": 10, "shadow_rays": 30}
    mitsuba = {"primary_mrays_per_s": 10.0, "shadow_mrays_per_s": 12.0,
               "render_mrays_per_s": 8.0}
    figures = performance.rays_per_core(rays, mitsuba, {"trace_1_thread_cpu_s": 1e-5})
    assert figures["primary"]["warpshade_mrays_per_s"] == 12.0
    assert figures["primary"]["single_ray_mrays_per_s"] == 8.0
    assert figures["primary"]["ratio_to_mitsuba"] == pytest.approx(1.2)
    assert figures["shadow"]["warpshade_mrays_per_s"] == 15.0
    assert figures["shadow"]["single_ray_mrays_per_s"] == 9.0
    assert figures["shadow"]["ratio_to_mitsuba"] == pytest.approx(1.25)
    del rays["wide_packets_primary_mrays_per_s"], rays["wide_shadow_packets_mrays_per_s"]
    before = performance.rays_per_core(rays, mitsuba, {"trace_1_thread_cpu_s": 1e-5})
    assert before["primary"]["ratio_to_embree"] == pytest.approx(8.0 / 7.0)
    assert before["shadow"]["ratio_to_embree"] == pytest.approx(9.0 / 6.0)
