"""The renderer without the job service: with the service's dependencies unimportable (an
import hook refuses them, as in an environment where `pip install warpshade` ran without the
`service` extra), `import warpshade`, `warpshade render --help` and a render work and write
the same bytes, and the service's commands say in one line what to install."""
from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CORNELL = ROOT / "scenes" / "usd" / "cornell_box.usda"
# What the service extra brings, by import name (fastapi's own starlette and pydantic too).
SERVICE_MODULES = ("fastapi", "starlette", "pydantic", "uvicorn", "sqlalchemy", "psycopg",
                   "procrastinate", "httpx")
INSTALL_LINE = "pip install 'warpshade[service]'"

# Runs `warpshade.cli.main(argv)` with the service's modules refused; prints every refused
# import on its last stderr line, so that an import tried and swallowed is seen too.
BLOCKED_MAIN = f"""
import importlib.abc, sys
BLOCKED, tried = {SERVICE_MODULES!r}, []

class Refuse(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCKED:
            tried.append(name)
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None

sys.meta_path.insert(0, Refuse())
from warpshade.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as done:
    code = done.code
print("refused:", ",".join(sorted(set(tried))), file=sys.stderr)
sys.exit(code)
"""


def without_service(*argv, code: str = BLOCKED_MAIN):
    """(exit code, stdout, stderr lines without the last, the imports refused)."""
    proc = subprocess.run([sys.executable, "-c", code, *map(str, argv)], capture_output=True,
                          text=True, timeout=600, cwd=ROOT)
    *lines, last = proc.stderr.splitlines()
    assert last.startswith("refused:"), proc.stderr
    refused = [m for m in last.removeprefix("refused:").strip().split(",") if m]
    return proc.returncode, proc.stdout, lines, refused


def test_import_warpshade_and_its_public_names_need_no_service_module():
    code = BLOCKED_MAIN.replace("from warpshade.cli import main", (
        "import warpshade\n"
        "from warpshade import RenderSettings, StageRenderer, render_file, SettingsError\n"
        "print(RenderSettings(spp=4).job_values())\n"
        "main = lambda argv: 0"))
    status, out, lines, refused = without_service(code=code)
    assert (status, lines, refused) == (0, [], [])
    assert out.strip() == ("{'spp': 4, 'shadows': False, 'seed': 0, 'aovs': [], 'half_aovs': [], "
                           "'semantic_taxonomy': 'class'}")


def test_render_help_and_a_render_need_no_service_module(tmp_path):
    status, out, lines, refused = without_service("render", "--help")
    assert (status, lines, refused) == (0, [], [])
    assert "--res WxH" in out and "--light-samples N" in out
    status, out, lines, refused = without_service("--help")
    assert status == 0 and refused == []
    assert "render" in out and "serve" in out  # the service's commands are listed

    alone, usual = tmp_path / "alone.exr", tmp_path / "usual.exr"
    args = ["render", CORNELL, "--res", "24x16", "--spp", "2", "-q"]
    status, out, lines, refused = without_service(*args, "-o", alone)
    assert (status, lines, refused) == (0, [], [])
    usual_run = subprocess.run([sys.executable, "-m", "warpshade.cli", *map(str, args), "-o",
                                usual], capture_output=True, text=True, timeout=600)
    assert usual_run.returncode == 0, usual_run.stderr
    assert alone.read_bytes() == usual.read_bytes()


@pytest.mark.parametrize("argv", [("serve", "--data", "DATA"), ("worker", "--data", "DATA"),
                                  ("submit", CORNELL), ("jobs",), ("workers",)])
def test_service_commands_say_in_one_line_what_to_install(tmp_path, argv):
    argv = [str(tmp_path / "data") if a == "DATA" else a for a in argv]
    status, out, lines, refused = without_service(*argv)
    assert status == 1 and out == ""
    [line] = lines
    assert line.startswith("warpshade: error: this command needs the job service's "
                           "dependencies (") and line.endswith(INSTALL_LINE), line
    assert refused and set(m.partition(".")[0] for m in refused) <= set(SERVICE_MODULES)
    assert not (tmp_path / "data").exists()


def test_the_service_dependencies_are_an_extra():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    def name(requirement: str) -> str:
        return re.split(r"[\[<>=]", requirement)[0].lower()

    base = {name(r) for r in project["dependencies"]}
    assert base == {"warp-lang", "usd-core", "openexr", "numpy", "pillow"}
    service = {name(r) for r in project["optional-dependencies"]["service"]}
    assert service == {"fastapi", "uvicorn", "sqlalchemy", "httpx", "psycopg", "procrastinate"}
    assert project["entry-points"]["warpshade.commands"] == {"service": "service.cli:add_commands"}


def test_the_cli_module_imports_no_service_module():
    """warpshade/cli.py learns the service's commands from the entry point, at parse time."""
    code = ("import sys, warpshade.cli\n"
            "print(sorted(m for m in sys.modules if m == 'service' or m.startswith('service.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    assert out.strip() == "[]"
