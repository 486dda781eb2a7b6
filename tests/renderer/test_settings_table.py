"""The settings table (warpshade/settings.py): one row per RenderSettings field generates the
`render` and `submit` flags with the library's defaults; library errors name the field, the
CLI names the flag; a job's stored settings read back as the same RenderSettings."""
from __future__ import annotations

import argparse

import pytest

import warpshade
from warpshade import cli
from warpshade.settings import JOB_SETTINGS, SETTINGS, RenderSettings

# One value each kind of setting refuses, and one it takes (not the default).
BAD = {"int": -7, "float": float("inf"), "bool": "yes", "text": "  ", "choice": "nope",
       "names": ("nope",), "resolution": (0, 5)}


def parsed(*argv) -> argparse.Namespace:
    return cli._parser().parse_args(list(argv))


def test_every_row_is_a_field_with_a_kind_and_a_help():
    assert list(SETTINGS) == [f for f in RenderSettings.__dataclass_fields__]
    for name, row in SETTINGS.items():
        assert row.name == name and row.kind in BAD and row.help
        assert row.default == RenderSettings.__dataclass_fields__[name].default
        assert (row.flag is None) or row.flag.startswith("--")
    assert JOB_SETTINGS == ("resolution", "camera", "spp", "adaptive", "shadows", "seed",
                            "aovs", "half_aovs", "semantic_taxonomy", "light_units",
                            "light_samples")


def test_render_has_a_flag_for_each_row_with_one_and_its_defaults_are_the_librarys():
    args = parsed("render", "stage.usda")
    assert set(args.setting_flags) == {n for n, r in SETTINGS.items() if r.flag}
    assert cli.settings_from_flags(args) == RenderSettings()
    job = parsed("submit", "stage.usda")
    assert job.setting_flags == tuple(n for n in JOB_SETTINGS if SETTINGS[n].flag)
    assert cli.settings_from_flags(job) == RenderSettings()


def test_flags_set_their_fields():
    args = parsed("render", "s.usda", "--res", "32x24", "--camera", "/Cam", "--frame", "7.5",
                  "--spp", "4", "--shadows", "--threads", "2", "--seed", "9", "--sampler",
                  "random", "--max-rays", "1000", "--purposes", "render, proxy", "--aov",
                  "depth,normal:half", "--aov", "primId", "--no-default-light",
                  "--light-units", "physical", "--light-samples", "8", "--adaptive", "0.01")
    assert cli.settings_from_flags(args) == RenderSettings(
        resolution=(32, 24), camera="/Cam", time=7.5, spp=4, shadows=True, threads=2, seed=9,
        sampler="random", max_rays=1000, purposes=("render", "proxy"),
        aovs=("depth", "normal", "primId"), half_aovs=("normal",), default_light=False,
        light_units="physical", light_samples=8, adaptive=0.01)
    job = parsed("submit", "s.usda", "--res", "32x24", "--spp", "4", "--light-units",
                 "physical", "--frames", "1:3", "--adaptive", "0.02")
    assert cli.settings_from_flags(job).job_values() == {
        "resolution": [32, 24], "spp": 4, "adaptive": 0.02, "shadows": False, "seed": 0,
        "aovs": [], "half_aovs": [], "semantic_taxonomy": "class", "light_units": "physical"}
    job = parsed("submit", "s.usda", "--aov", "depth:half,semantic,depth", "--semantic-taxonomy",
                 "material")
    assert cli.settings_from_flags(job).job_values() == {
        "spp": 1, "shadows": False, "seed": 0, "aovs": ["depth", "semantic"],
        "half_aovs": ["depth"], "semantic_taxonomy": "material"}


@pytest.mark.parametrize("name", list(SETTINGS))
def test_a_bad_value_is_named_by_its_field_in_the_library(name):
    with pytest.raises(warpshade.SettingsError) as error:
        RenderSettings(**{name: BAD[SETTINGS[name].kind]})
    assert error.value.field == name
    assert str(error.value) == f"{name}: {error.value.reason}"
    assert "--" not in str(error.value)


@pytest.mark.parametrize("flags, message", [
    (("--spp", "0"), "--spp: 0 is not a whole number from 1 to 65536"),
    (("--threads", "0"), "--threads: 0 is not a whole number >= 1"),
    (("--seed", "-1"), "--seed: -1 is not a whole number from 0 to 2147483647"),
    (("--camera", " "), "--camera: ' ' is empty or not text"),
    (("--purposes", "beauty"), "--purposes: beauty: choose from default, render, proxy, guide"),
    (("--aov", "beauty:half"), "--aov: beauty: choose from depth, normal"),
    (("--light-samples", "5000"), "--light-samples: 5000 is not a whole number from 1 to 4096"),
    (("--frame", "nan"), "--frame: nan is not a finite number"),
    (("--adaptive", "0"), "--adaptive: 0.0 is not a finite number above 0"),
])
def test_the_cli_names_the_flag(flags, message):
    with pytest.raises(cli.UsageError) as error:
        cli.settings_from_flags(parsed("render", "s.usda", *flags))
    assert str(error.value).startswith(message), str(error.value)


def test_a_bad_flag_is_one_line_and_exit_1(capsys):
    assert cli.main(["render", "s.usda", "-o", "x.exr", "--spp", "0"]) == 1
    assert capsys.readouterr().err.splitlines() == [
        "warpshade: error: --spp: 0 is not a whole number from 1 to 65536"]


def test_a_jobs_stored_settings_read_back_as_the_same_settings():
    settings = RenderSettings(resolution=[32, 24], camera="/Cam", spp=4, shadows=True,
                              seed=3, light_units="physical", light_samples=8)
    assert settings.resolution == (32, 24)  # lists become tuples: the settings stay hashable
    stored = {**settings.job_values(), "max_samples": 100, "origin_time": 1}
    assert RenderSettings.from_job_values(stored) == settings
    assert RenderSettings.from_job_values(stored, time=2.0, threads=3) == settings.replace(
        time=2.0, threads=3)
    assert RenderSettings().job_values() == {"spp": 1, "shadows": False, "seed": 0, "aovs": [],
                                             "half_aovs": [], "semantic_taxonomy": "class"}
