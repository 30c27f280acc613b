"""The command line: plan rendering, config show, and one-line errors with exit status 2."""

from __future__ import annotations

import subprocess
import sys
import tomllib

from harvester.app.cli import main
from harvester.config import Config, config_from_mapping


def test_plan_paper_examples(capsys):
    assert main(["plan", "--paper-examples"]) == 0
    out = capsys.readouterr().out
    assert "Fig. 11(a)" in out and "Fig. 11(b)" in out and "Fig. 4(a)" in out
    assert "drag: towards (+46.2, -19.1) mm" in out
    assert "bottom push: zigzag  (n_h = 2" in out
    assert "bottom push: single  (n_h = 5" in out


def test_plan_layers_grid_and_path(capsys):
    assert main(["plan", "--layer", "4=L_C,C_C,R_F", "--layer", "1=C_C,L_C"]) == 0
    out = capsys.readouterr().out
    grid = out.split("layer 4 (bottom)\n")[1].splitlines()[:4]
    assert grid == [
        "        L      C      R",
        "  R    [.]    [.]    [.]",
        "  C    [#]    [#]    [.]",
        "  F    [.]    [.]    [#]",
    ]
    assert "single push towards R_F" in out
    assert "direction D = (+35.4, -35.4) mm" in out
    assert " top      push back " in out


def test_config_show_is_loadable_toml(capsys, tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[separation]\nr = 0.03\n")
    assert main(["config", "show", "--config", str(f)]) == 0
    out = capsys.readouterr().out
    c = config_from_mapping(tomllib.loads(out))
    assert c.separation.r == 0.03 and c.arm == Config().arm


def test_bad_config_is_one_line_and_exit_2(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[separation]\nr = -1\n")
    for args in (["config", "show", "--config", str(f)], ["--config", str(f), "plan"]):
        proc = subprocess.run(
            [sys.executable, "-m", "harvester.app.cli", *args], capture_output=True, text=True
        )
        assert proc.returncode == 2
        assert proc.stdout == ""
        lines = proc.stderr.strip().splitlines()
        assert lines == [f"harvester: error: {f}: separation.r: must be > 0 (got -1.0)"]


def test_bad_plan_arguments(capsys):
    assert main(["plan", "--layer", "4=Q_Q"]) == 2
    assert "not a block name: 'Q_Q'" in capsys.readouterr().err
    assert main(["plan", "--size", "0.03,0,0.03"]) == 2
    assert "--size" in capsys.readouterr().err
