"""One convention over the package's CLIs: right program names, defaults in --help, underscore
flags with dashed aliases, lists given either way, bad input as one stderr line and exit code 2."""
import configparser
import importlib
import os
import pathlib
import subprocess
import sys

import pytest

from prefmmt_jax import cli_common as cli

REPO = pathlib.Path(__file__).resolve().parent.parent
CLIS = {  # console script -> (module, a bad argument value, a bad input that only the run finds)
    "prefmmt-train-reward": ("prefmmt_jax.train_reward", ["--env", "x", "--n_epochs", "ten"],
                             ["--env", "x", "--dataset", "{tmp}/missing.hdf5", "--data_dir", "{tmp}"]),
    "prefmmt-datasets": ("prefmmt_jax.generate.cli", ["--preset", "huge"],
                         ["--tasks", "nonsense", "--cache_dir", "{tmp}", "--no_compile_cache", "--no_progress"]),
    "prefmmt-table1": ("prefmmt_jax.table1.cli", ["--seeds", "a"],
                       ["--methods", "DPO", "--results_dir", "{tmp}", "--render_only"]),
    "prefmmt-fetch-labels": ("prefmmt_jax.labels_fetch", ["--out", "{tmp}", "--timeout", "soon"],
                             ["--url", "file:///nonexistent/pt.tar.gz", "--out", "{tmp}"]),
}


def test_console_scripts_are_these_four_with_their_program_names():
    parser = configparser.ConfigParser()
    parser.read(REPO / "setup.cfg")
    scripts = dict(line.split(" = ") for line in parser["options.entry_points"]["console_scripts"].strip().splitlines())
    assert {k: v.split(":")[0] for k, v in scripts.items() if k in CLIS} == {k: v[0] for k, v in CLIS.items()}
    for name, (module, _, _) in CLIS.items():
        assert importlib.import_module(module).build_parser().prog == name


@pytest.mark.parametrize("name", sorted(CLIS))
def test_help_shows_every_default(name, capsys):
    module = importlib.import_module(CLIS[name][0])
    assert module.main(["--help"]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: {name} ")
    optional = [a for a in module.build_parser()._actions
                if a.option_strings and not a.required and a.dest != "help" and a.help is not cli.argparse.SUPPRESS]
    assert text.split("\noptions:\n", 1)[1].count("(default:") == len(optional)


@pytest.mark.parametrize("name", sorted(CLIS))
def test_bad_input_is_one_stderr_line_and_exit_2(name, tmp_path, capsys):
    module = importlib.import_module(CLIS[name][0])
    for argv in CLIS[name][1:]:
        argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
        assert module.main(argv) == 2, argv
        captured = capsys.readouterr()
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"{name}: error: "), captured.err
        assert "Traceback" not in captured.err


def test_flag_spellings_and_lists():
    from prefmmt_jax.table1.cli import build_parser as table1
    from prefmmt_jax.generate.cli import build_parser as datasets
    a = table1().parse_args(["--seeds", "0,1", "--tasks", "drawer-open", "hopper-medium-replay", "--results-dir", "R"])
    b = table1().parse_args(["--seeds", "0", "1", "--tasks", "drawer-open,hopper-medium-replay", "--results_dir", "R"])
    assert a.seeds == b.seeds == (0, 1) and a.tasks == b.tasks and a.results_dir == b.results_dir == "R"
    d = datasets().parse_args(["--mjx-impl", "warp", "--out", "C", "--no-progress"])   # older spellings
    assert (d.mjx_impl, d.cache_dir, d.no_progress) == ("warp", "C", True)
    for parser in (table1(), datasets()):
        assert "--cache_dir" in parser._option_string_actions     # one name for the data cache


def test_pt_flags_map_onto_our_config():
    from prefmmt_jax.train_reward import build_parser, model_overrides
    args = build_parser().parse_args(["--env", "e", "--transformer.embd_dim", "128", "--transformer.n_head", "2",
                                      "--transformer.use_weighted_sum", "False", "--transformer.train_type", "sum",
                                      "--logging.output_dir", "out", "--use_human_label", "false", "--eval_period", "7"])
    assert model_overrides(args, "PT") == {"embed_dim": 128, "n_head": 2, "use_weighted_sum": False,
                                           "score_reduction": "sum"}
    assert (args.output_dir, args.use_human_label, args.eval_every) == ("out", False, 7)
    with pytest.raises(cli.PrefMMTInputError, match="configures PT"):
        model_overrides(args, "PrefMMT")


def test_importing_the_envs_keeps_stdout_clean():
    """MJX prints 'Failed to import warp' on import without warp-lang; the datasets CLI prints JSON."""
    out = subprocess.run([sys.executable, "-c", "import prefmmt_jax.envs, prefmmt_jax.generate.cli"],
                         cwd=REPO, capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert out.returncode == 0, out.stderr
    assert out.stdout == ""
