"""The Dockerfile, checked without a container engine (none runs on the machines that build
this project): its install is scripts/test.sh's (what CI runs) step for step and the README's
quick start is part of it, each with the extras of what it runs (the image: the service; CI:
the service and the tests); the warmup runs as the non-root user into the kernel cache the
service reads; the entry point, port and health check agree with each other and with the
API; everything it copies exists and is not excluded by .dockerignore. Its health-check
command is run against a live API."""
from __future__ import annotations

import fnmatch
import json
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    joined, pending = [], ""
    for line in path.read_text().splitlines():
        if not pending and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        joined.append(pending + line)
        pending = ""
    assert not pending, "a continuation line ends the Dockerfile"
    parsed = []
    for line in joined:
        word, _, rest = line.strip().partition(" ")
        parsed.append((word.upper(), rest.strip()))
    return parsed


def normalized(command: str) -> str:
    """An install command with what may differ between CI and the image taken out: quiet
    flags, editable installs and extras (`-e '.[test]'` is `.`), and `.venv/bin/pip` spelled
    as `.venv/bin/python -m pip`."""
    words = [w for w in shlex.split(command) if w not in ("-q", "-e")]
    words = [re.sub(r"\[[^\]]*\]$", "", w) for w in words]
    text = " ".join(words)
    return re.sub(r"(\S*/bin/)pip\b", r"\1python -m pip", text)


def is_install(command: str) -> bool:
    """A step that builds the environment: creates the venv, or runs something from it other
    than the test suite."""
    return (command.startswith("python3 -m venv")
            or (command.startswith(".venv/bin/") and " pytest" not in command))


def dockerfile_steps() -> list[str]:
    commands = []
    for word, args in instructions(DOCKERFILE):
        if word == "RUN":
            commands += [c.strip() for c in args.split("&&") if is_install(c.strip())]
    return commands


def ci_steps() -> list[str]:
    commands = []
    for line in (ROOT / "scripts" / "test.sh").read_text().splitlines():
        line = line.split(" #")[0].strip()
        if line and not line.startswith("#") and is_install(line):
            commands.append(line)
    return commands


def readme_quick_start() -> list[str]:
    """The README's quick start: the commands of its first shell block's first line."""
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)```", readme, re.S).group(1)
    return [c.strip() for c in block.splitlines()[0].split("&&")]


def readme_steps() -> list[str]:
    """The quick start's steps before the first render."""
    return [c for c in readme_quick_start() if is_install(c) and "warpshade render" not in c]


def dockerfile_install() -> list[str]:
    return [normalized(c) for c in dockerfile_steps()]


def ci_install() -> list[str]:
    return [normalized(c) for c in ci_steps()]


def readme_install() -> list[str]:
    return [normalized(c) for c in readme_steps()]


def installed_extras(steps: list[str]) -> set[str]:
    """The extras the project is installed with (``.[service,test]``) by install steps."""
    extras = set()
    for step in steps:
        for word in shlex.split(step):
            match = re.fullmatch(r"\.\[([^\]]*)\]", word)
            if match:
                extras |= {e.strip() for e in match[1].split(",")}
    return extras


def service_commands() -> set[str]:
    """The `warpshade` commands the job service registers (they need its extra)."""
    import argparse

    from service.cli import add_commands

    commands = argparse.ArgumentParser().add_subparsers()
    add_commands(commands)
    return set(commands.choices)


def test_the_image_installs_exactly_as_ci_does():
    """The same install; the warmup differs only in its compile tiers: CI's renders are small
    (the quick tier), the image's workers render frames of any size (both tiers)."""
    ci = ci_install()
    assert ci == [
        "python3 -m venv .venv", ".venv/bin/python -m pip install --upgrade pip",
        ".venv/bin/python -m pip install .", ".venv/bin/warpshade warmup --tier quick"]
    image = dockerfile_install()
    assert image[-1] == ".venv/bin/warpshade warmup"  # every tier
    assert image[:-1] == ci[:-1]
    # The README's quick start is the same install, less the pip upgrade and the warmup.
    assert readme_install() == ["python3 -m venv .venv", ".venv/bin/python -m pip install ."]


def test_each_install_brings_the_extras_of_what_it_runs():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert installed_extras(ci_steps()) == {"service", "test"}
    assert installed_extras(dockerfile_steps()) == {"service"}  # serve and worker, no tests
    assert installed_extras(ci_steps()) <= set(project["optional-dependencies"])
    # The README's first command installs what it runs: the service's commands need its extra.
    runs = {c.split("warpshade ", 1)[1].split()[0] for c in readme_quick_start()
            if "bin/warpshade " in c}
    assert "render" in runs
    if runs & service_commands():
        assert "service" in installed_extras(readme_steps()), runs


def test_extras_are_read_from_the_install_target():
    assert installed_extras([".venv/bin/python -m pip install -q -e '.[service,test]'"]) == {
        "service", "test"}
    assert installed_extras([".venv/bin/pip install -e ."]) == set()
    assert {"serve", "worker", "submit", "jobs"} <= service_commands()
    assert "render" not in service_commands()


def test_the_install_steps_are_compared_as_written():
    """The comparison can fail: a different target, an added step or a missing warmup."""
    assert normalized(".venv/bin/python -m pip install -q -e '.[test]'") == \
        ".venv/bin/python -m pip install ."
    assert normalized(".venv/bin/pip install -e .") == ".venv/bin/python -m pip install ."
    assert normalized(".venv/bin/python -m pip install ./service") != \
        normalized(".venv/bin/python -m pip install .")
    assert not is_install(".venv/bin/python -m pytest -q -ra")
    assert is_install(".venv/bin/warpshade warmup")


def test_the_warmup_runs_as_the_service_user_into_the_cache_it_reads():
    steps = instructions(DOCKERFILE)
    assert steps[0] == ("FROM", "python:3.11-slim")
    users = [(i, args) for i, (word, args) in enumerate(steps) if word == "USER"]
    assert [u for _, u in users] == ["warpshade"]  # one USER, never root again
    [(run_at, run)] = [(i, args) for i, (word, args) in enumerate(steps)
                       if word == "RUN" and "warpshade warmup" in args]
    assert run_at > users[0][0], "warmup must run as the non-root user"
    assert "useradd" in steps[1][1] and "warpshade" in steps[1][1]
    env = dict(re.findall(r"(\w+)=(\S+)", " ".join(a for w, a in steps if w == "ENV")))
    assert env["WARP_CACHE_PATH"] == "/home/warpshade/.cache/warp"
    assert env["PATH"].startswith("/opt/warpshade/.venv/bin:")
    assert ("WORKDIR", "/opt/warpshade") in steps


def test_entry_point_port_and_health_check_agree_with_the_api():
    from service.settings import DEFAULT_PORT

    steps = dict(instructions(DOCKERFILE))
    entry = json.loads(steps["ENTRYPOINT"])
    assert entry[:2] == ["warpshade", "serve"]
    options = dict(zip(entry[2::2], entry[3::2]))
    assert options == {"--host": "0.0.0.0", "--port": str(DEFAULT_PORT), "--data": "/data"}
    assert steps["EXPOSE"] == str(DEFAULT_PORT)
    assert json.loads(steps["VOLUME"]) == ["/data"]
    # The API's unauthenticated health route, on the port the entry point serves.
    assert f"'http://127.0.0.1:{DEFAULT_PORT}/healthz'" in health_check()[-1]


def health_check() -> list[str]:
    args = dict(instructions(DOCKERFILE))["HEALTHCHECK"]
    return json.loads(args[args.index("CMD ") + 4:])


def test_the_health_check_command_passes_against_a_live_api_and_fails_without_one(tmp_path):
    from service.settings import DEFAULT_PORT, ServiceSettings
    from test_service_api import LiveServer

    command = health_check()
    assert command[:2] == ["python", "-c"]
    server = LiveServer(ServiceSettings(data_dir=tmp_path / "data", token="secret-secret-secret"))
    try:
        port = server.url.rsplit(":", 1)[1]
        code = command[2].replace(f":{DEFAULT_PORT}/", f":{port}/")
        assert subprocess.run([sys.executable, "-c", code], timeout=30).returncode == 0
    finally:
        server.close()
    gone = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=30)
    assert gone.returncode == 1 and "Connection refused" in gone.stderr


def test_everything_the_image_copies_exists_and_is_not_ignored():
    ignored = [line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#")]
    copied = []
    for word, args in instructions(DOCKERFILE):
        if word == "COPY":
            sources = [a for a in shlex.split(args) if not a.startswith("--")][:-1]
            copied += [s.rstrip("/") for s in sources]
    for source in copied:
        assert (ROOT / source).exists(), source
        assert not any(fnmatch.fnmatch(source, pattern) for pattern in ignored), source
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert project["project"]["readme"] in copied
    packages = project["tool"]["setuptools"]["packages"]["find"]["include"]
    assert sorted(p.rstrip("*") for p in packages) == sorted(
        c for c in copied if (ROOT / c).is_dir())


@pytest.mark.parametrize("command, expected", [
    ("python3 -m venv .venv", True), (".venv/bin/warpshade warmup", True),
    ("bash scripts/postgres.sh", False), (".venv/bin/python -m pytest -q", False),
])
def test_which_ci_lines_are_install_steps(command, expected):
    assert is_install(command) is expected
