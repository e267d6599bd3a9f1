"""One exit convention for every tool (training.cli): 2 = bad input, 1 = a failure while running."""
import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from training.cli import BAD_INPUT, FAILURE, BadInput, Failure, run_main

REPO = Path(__file__).resolve().parents[1]


def _run(module, *args, env=None, timeout=120):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_run_main_maps_exceptions_to_exit_codes(capsys):
    def raising(error):
        def main(argv):
            raise error
        return main

    cases = [(ValueError("bad value"), BAD_INPUT), (FileNotFoundError("no such file x.json"), BAD_INPUT),
             (FileExistsError("out exists"), BAD_INPUT), (BadInput("missing 'k'"), BAD_INPUT),
             (json.JSONDecodeError("not JSON", "{", 0), BAD_INPUT), (Failure("nobody listened"), FAILURE),
             (TimeoutError("no node after 2 s"), FAILURE), (RuntimeError("CUDA out of memory"), FAILURE),
             (KeyboardInterrupt(), 130)]
    for error, code in cases:
        assert run_main(raising(error), []) == code, error
        err = capsys.readouterr().err
        assert err.splitlines()[-1].startswith("error: "), err
        unexpected = isinstance(error, RuntimeError) and not isinstance(error, Failure)
        assert ("Traceback" in err) == unexpected, err  # expected errors: one line only
    assert run_main(lambda argv: None, []) == 0 and run_main(lambda argv: 3, []) == 3
    with pytest.raises(SystemExit):  # argparse's own exit (2 on bad flags) passes through
        run_main(raising(SystemExit(2)), [])


def test_bad_input_exits_2(tmp_path):
    (tmp_path / "ann.json").write_text("[]")
    cases = [
        ("training.evaluate", ["--predictions", tmp_path / "missing.json", "--annotations", tmp_path / "ann.json"],
         "missing.json"),
        ("training.compare", ["--runs", tmp_path / "no_run"], "no_run"),
        ("training.benchmark", ["--node", tmp_path], "unrecognized arguments: --node"),  # moved to lidar_grounding_ros
        ("lidar_grounding_ros.benchmark", ["--node", tmp_path / "no_model"], "not a checkpoint directory"),
        ("lidar_grounding_ros.replay", [tmp_path / "no_bag"], "does not exist"),
        ("lidar_grounding_ros.evaluate_bag", [tmp_path / "no_bag", "--ground-truth", tmp_path / "gt"],
         "does not exist"),
    ]
    for module, args, expected in cases:
        done = _run(module, *args)
        assert done.returncode == BAD_INPUT, (module, done.stdout + done.stderr)
        assert expected in done.stderr and "Traceback" not in done.stderr, (module, done.stderr)


def test_a_failure_while_running_exits_1(ros_env):
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not installed")
    from lidar_grounding_ros.dds import ros_env as with_dds_defaults

    env = with_dds_defaults(ros_env)
    env["ROS_DOMAIN_ID"] = str((int(env["ROS_DOMAIN_ID"]) + 113) % 232)  # an empty domain: nobody listens
    done = _run("lidar_grounding_ros.say", "the car", "--topic", "/nobody/command", "--wait", "0.5", "--hold", "0",
                env=env, timeout=60)
    assert done.returncode == FAILURE, done.stdout + done.stderr
    assert "error: no subscriber on /nobody/command" in done.stderr and "Traceback" not in done.stderr


def test_training_never_imports_lidar_grounding_ros():
    """The layering of docs/ARCHITECTURE.md: training may not import the ROS package, lazily or not."""
    offenders = []
    for path in sorted((REPO / "training").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.relative_to(REPO)}:{node.lineno} {n}" for n in names
                          if n.split(".")[0] == "lidar_grounding_ros"]
    assert not offenders, offenders
