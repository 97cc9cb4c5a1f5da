"""The package's setup contract: the CLI, the DDS environment, and what every script exports."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from physreflect_ros.cli.main import build_parser
from physreflect_ros.rosenv import RosEnvError, parse_domain_id, pick_domain_id, ros_env

ROOT = Path(__file__).resolve().parents[1]


def test_ros_env_forces_loopback_and_keeps_an_explicit_domain() -> None:
    env = ros_env(17, base={"ROS_LOCALHOST_ONLY": "1", "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["ROS_DOMAIN_ID"] == "17"
    assert "ROS_LOCALHOST_ONLY" not in env
    assert ros_env(base={"ROS_DOMAIN_ID": "5"})["ROS_DOMAIN_ID"] == "5"
    assert 10 <= int(ros_env(base={})["ROS_DOMAIN_ID"]) < 100


@pytest.mark.parametrize("bad", ["-1", "102", "abc", ""])
def test_bad_domain_ids_are_refused_by_name(bad: str) -> None:
    with pytest.raises(RosEnvError, match="ROS_DOMAIN_ID"):
        parse_domain_id(bad)


def test_a_bad_domain_id_in_the_environment_is_one_line_not_a_traceback(monkeypatch, capsys) -> None:
    from physreflect_ros.cli.main import main

    monkeypatch.setenv("ROS_DOMAIN_ID", "500")
    assert main(["info"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "error: ROS_DOMAIN_ID must be in 0..101, got 500"


def test_picked_domains_differ_between_runs() -> None:
    assert len({pick_domain_id(s) for s in range(90)}) == 90


@pytest.mark.parametrize("script", [".ci/run", "scripts/setup.sh", "scripts/test.sh", "scripts/demo.sh"])
def test_every_script_keeps_dds_on_loopback(script: str) -> None:
    text = (ROOT / script).read_text()
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" in text or "source scripts/env.sh" in text, script
    env_sh = (ROOT / "scripts/env.sh").read_text()
    assert "export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" in env_sh and "ROS_DOMAIN_ID" in env_sh


def test_ci_runs_make_test_and_readme_shows_the_two_commands() -> None:
    assert "make test" in (ROOT / ".ci/run").read_text()
    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    commands = [ln.strip() for ln in quick.splitlines() if ln.strip().startswith("make ")]
    assert commands == ["make demo", "make test"], commands


def test_every_dependency_is_pinned_and_torch_is_the_cpu_pin() -> None:
    lines = [ln.split("#")[0].strip() for ln in (ROOT / "requirements.txt").read_text().splitlines()]
    reqs = [ln for ln in lines if ln]
    assert reqs and all("==" in r for r in reqs), [r for r in reqs if "==" not in r]
    assert "torch==2.13.0" in reqs


def test_cli_lists_subcommands_and_each_has_help() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    names = list(sub.choices)
    assert "info" in names
    for name in names:
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([name, "--help"])
        assert exc.value.code == 0, name


def test_console_script_runs() -> None:
    exe = Path(sys.executable).with_name("physreflect")
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    assert "info" in out.stdout


def test_no_path_outside_the_clone() -> None:
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    offenders = []
    for rel in tracked.split():
        path = ROOT / rel
        if path.suffix not in {".py", ".sh", ".yaml", ".txt", ".cfg", ".toml", ".ini", ".md", ""} or not path.is_file():
            continue
        text = path.read_text(errors="ignore")
        if rel == "test/test_foundation.py":  # this test names the patterns it looks for
            continue
        if "/work/" in text or "../shared" in text:
            offenders.append(rel)
    assert not offenders, f"files naming paths outside the clone: {offenders}"
