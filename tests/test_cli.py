"""``python -m trainer``: the parser, and each subcommand driven in-process on tiny synthetic data."""
import json
import re
import subprocess
import sys

import numpy as np
import pytest

from addon.core.blend import blend
from trainer.cli import COMMANDS, build_parser, main
from trainer.data.exr import read_exr, rgb, write_exr
from trainer.data.synthetic import SyntheticConfig, make_dataset

TINY = SyntheticConfig(n_scenes=2, size=16, budgets=(1.0, 2.0), runs=2, seed=3)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("cli"), TINY)


def _subparsers():
    parser = build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return action.choices


def test_every_subcommand_and_option_has_help():
    subparsers = _subparsers()
    assert set(subparsers) == {"train", "blend", "evaluate", "plot", "synth", "demo", "bench", "trainset", "render",
                               "serve"}
    for name, sub in subparsers.items():
        assert sub.description, name
        for action in sub._actions:
            assert action.help, f"{name} {action.option_strings} has no help text"


def test_render_options_are_registered():
    args = build_parser().parse_args(["render", "--scene", "pkg", "--algorithm", "sppm", "--time", "1.5",
                                      "--seed", "3", "--out", "x.exr", "--spp-per-pass", "8"])
    assert (args.algorithm, args.time, args.seed, args.spp_per_pass) == ("sppm", 1.5, 3, 8)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["render", "--scene", "pkg", "--algorithm", "bdpt", "--time", "1", "--out", "x"])


def test_train_then_blend_writes_the_blend_of_the_weights(tiny, tmp_path, capsys):
    model = tmp_path / "model.npz"
    assert main(["train", "--dataset", str(tiny.root), "--out", str(model), "--max-pixels", "512"]) == 0
    a = tiny.root / "synthetic01/budget_1/run_0/a.exr"
    b = tiny.root / "synthetic01/budget_1/run_0/b.exr"
    out, weights = tmp_path / "blended.exr", tmp_path / "w.exr"
    assert main(["blend", "--a", str(a), "--b", str(b), "--model", str(model), "--out", str(out),
                 "--weights", str(weights)]) == 0
    w = read_exr(weights).channels["weight"]
    assert w.shape == (16, 16) and np.all((w >= 0) & (w <= 1))
    assert np.any(w == 0.5)                    # the synthetic black rectangle has no features
    expected = blend(w, rgb(read_exr(a)), rgb(read_exr(b)))
    np.testing.assert_allclose(rgb(read_exr(out)), expected, rtol=1e-6)
    assert "pixel(s) without features got 0.5" in capsys.readouterr().out


def test_blend_with_a_missing_file_names_it(tiny, tmp_path, capsys):
    a = tiny.root / "synthetic01/budget_1/run_0/a.exr"
    code = main(["blend", "--a", str(a), "--b", str(tmp_path / "missing.exr"), "--model", str(tmp_path / "m.npz"),
                 "--out", str(tmp_path / "o.exr")])
    assert code == 2 and "m.npz" in capsys.readouterr().err


def test_blend_refuses_renders_of_different_sizes(tiny, tmp_path, capsys):
    model = tmp_path / "model.npz"
    main(["train", "--dataset", str(tiny.root), "--out", str(model), "--max-pixels", "256"])
    small = tmp_path / "small.exr"
    write_exr(small, {c: np.zeros((4, 4)) for c in "RGB"})
    capsys.readouterr()
    assert main(["blend", "--a", str(tiny.root / "synthetic00/budget_1/run_0/a.exr"), "--b", str(small),
                 "--model", str(model), "--out", str(tmp_path / "o.exr")]) == 2
    assert re.fullmatch(r"error: .*16x16 but .*small.exr is 4x4\n", capsys.readouterr().err)


def test_synth_and_evaluate_through_python_dash_m(tmp_path):
    run = lambda *args: subprocess.run([sys.executable, "-m", "trainer", *args], capture_output=True,
                                       text=True, timeout=300)
    done = run("synth", "--out", str(tmp_path / "d"), "--scenes", "2", "--size", "12", "--runs", "2")
    assert done.returncode == 0, done.stderr
    done = run("evaluate", "--dataset", str(tmp_path / "d"), "--out", str(tmp_path / "r"), "--max-pixels", "256")
    assert done.returncode == 0, done.stderr
    assert "median forest / average" in done.stdout
    assert {p.name for p in (tmp_path / "r").iterdir()} == {"errors.csv", "errors.json", "errors.png", "scaled.png"}
    done = run("evaluate", "--dataset", str(tmp_path / "nothing"), "--out", str(tmp_path / "r2"))
    assert done.returncode == 2 and "index.json" in done.stderr


def test_plot_draws_the_error_against_time_of_an_errors_json(tmp_path, capsys):
    records = [{"scene": scene, "budget": t, "total_time": 2 * t, "method": method, "relmse": 1.0 / t + k,
                "rmse": 1.0, "runs": 2}
               for scene in ("one", "two") for t in (1.0, 2.0) for k, method in enumerate(("a_full", "forest"))]
    (tmp_path / "errors.json").write_text(json.dumps({"records": records}))
    assert main(["plot", "--records", str(tmp_path / "errors.json"), "--out", str(tmp_path / "e.png"),
                 "--scenes", "two", "--title", "T"]) == 0
    assert (tmp_path / "e.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["plot", "--records", str(tmp_path / "errors.json"), "--out", str(tmp_path / "f.png"),
                 "--scenes", "three"]) == 2
    assert "no records of scene(s) three" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("[1, 2]")
    assert main(["plot", "--records", str(tmp_path / "bad.json"), "--out", str(tmp_path / "f.png")]) == 2
    assert "not an errors.json" in capsys.readouterr().err and not (tmp_path / "f.png").exists()


def test_demo_prints_the_error_table(tmp_path, capsys):
    assert main(["demo", "--scenes", "2", "--max-pixels", "512", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "synthetic01" in out and "forest" in out
    assert (tmp_path / "results/errors.csv").is_file()


def test_bench_json_lines_have_stable_names(capsys):
    # The core suite only: the render and leave-one-out suites belong to make bench, not make test.
    assert main(["bench", "--json", "--quick", "--suite", "bench.core"]) == 0
    captured = capsys.readouterr()
    figures = [json.loads(line) for line in captured.out.splitlines()]
    assert all(set(f) == {"name", "value", "unit"} for f in figures)
    by_name = {f["name"]: f["value"] for f in figures}
    for name in ("feature_bytes_720p", "synthetic_blend_over_average", "synthetic_scenes_blend_lt_average"):
        assert name in by_name
    assert 0 < by_name["synthetic_blend_over_average"] < 1
    assert by_name["feature_bytes_720p"] < by_name["feature_bytes_720p_dense_512"]


def test_commands_table_names_are_unique():
    names = [row[0] for row in COMMANDS]
    assert len(names) == len(set(names))
