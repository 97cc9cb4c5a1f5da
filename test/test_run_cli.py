"""`physreflect run`'s own bookkeeping: what it prints when the user interrupts a multi-episode run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from physreflect_ros.cli import run as run_cli
from physreflect_ros.cli.main import build_parser
from physreflect_ros.nodes.episode_client import EpisodeOutcome

ROOT = Path(__file__).resolve().parents[1]


class StandInLauncher:
    """Launcher's surface without node processes: the graph itself is not what this test is about."""

    def __init__(self, specs: Any, **kw: Any) -> None:
        self.domain_id = 77

    def start(self) -> None:
        pass

    def stop(self) -> dict[str, int]:
        return {"arm_driver": -2}

    def poll(self) -> None:
        pass


def test_ctrl_c_after_finished_episodes_reports_them(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    import physreflect_ros.graph.launcher as launcher

    def drive(args: Any, launcher: Any, say: Any, seed: Any, outcomes: list[Any]) -> None:
        for e in range(3):  # three episodes end, then the user presses Ctrl-C in the fourth
            outcomes.append(EpisodeOutcome(e + 1, 100 + e, "table_busy", success=e != 1, reason="success",
                                           steps=10, stage_names=["pick"], stages_done=[e != 1]))
        raise KeyboardInterrupt

    monkeypatch.setattr(launcher, "Launcher", StandInLauncher)
    monkeypatch.setattr(run_cli, "_drive", drive)
    args = build_parser().parse_args(["run", "--task", "table_busy", "--episodes", "5", "--models",
                                      str(ROOT / "models"), "--bag", str(tmp_path / "bag")])
    assert run_cli.run(args) == 130
    out = capsys.readouterr().out
    assert "interrupted after 3 finished episode(s) of 5" in out
    assert "success 2/3 (interrupted: 3 of 5 episodes finished)" in out
    assert out.count("episode ") >= 3
