"""Property-based CLI test: whatever arguments a user types, a run ends with exit 0, or with
exit 2 and exactly one ``distalign: error:`` line on stderr -- never a traceback.

Each example starts from a small valid command and replaces up to two of its arguments with
values drawn from wide strategies (numbers of every sign and size, inf, NaN, empty and odd
strings, unknown names, odd paths), so a bad value is reached past every check before it --
a fully random command line would almost always stop at the first bad option. Counts that
would make a *valid* run long (steps, episodes, horizon, segments) are drawn from the values
that are invalid or small, so every example finishes in seconds.

The examples are derandomized so that CI runs the same set every time (a failure is
reproducible with its printed command), and ``main`` is called in-process: an exception
escaping it fails the test with its traceback.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from distalign.cli import main

SETTINGS = settings(max_examples=100, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow,
                                           HealthCheck.function_scoped_fixture])

odd_text = st.one_of(
    st.sampled_from(["", " ", "-", "--", "nan", "NaN", "inf", "-inf", "1e400", "0x10", "1,2",
                     "[]", "{}", "null", "true", "é", "a" * 300, "../..", "-1"]),
    st.text(alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
            max_size=10))
numbers = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 2**31, 2**32 - 1, 2**32, 2**63, 2**64, 10**15, 0.5, 1e-300,
                     1e300, float("inf"), float("-inf"), float("nan")]))
wild = st.one_of(numbers.map(str), numbers.map(str), odd_text)
# counts that keep a valid run short: invalid (<= 0, huge, not a number) or small
short_count = st.one_of(st.integers(max_value=0), st.integers(min_value=10**12),
                        st.sampled_from([1, 2, 30]), odd_text).map(str)

_TMP: list[str] = []


@pytest.fixture(autouse=True)
def _cleanup():
    yield
    while _TMP:
        shutil.rmtree(_TMP.pop(), ignore_errors=True)


def _tmpdir() -> Path:
    d = tempfile.mkdtemp(prefix="distalign-fuzz-")
    (Path(d) / "a-file").write_text("not a directory\n")
    _TMP.append(d)
    return Path(d)


def odd_out(tmp: Path) -> st.SearchStrategy[str]:
    return st.sampled_from(["", str(tmp / "a-file"), str(tmp / "a-file" / "sub"),
                            "/proc/distalign-x", "/sys/distalign-x", str(tmp)])


def _run(argv: list[str], capsys) -> None:
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own exits (usage errors)
        code = e.code if isinstance(e.code, int) else 2
    err = capsys.readouterr().err
    assert code in (0, 2), f"exit {code} for {argv!r}; stderr: {err[-2000:]}"
    assert "Traceback" not in err, f"traceback for {argv!r}:\n{err[-4000:]}"
    if code == 2:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.startswith("distalign: error:")]
        assert len(errors) == 1, f"expected one error line for {argv!r}, got:\n{err[-2000:]}"


def _command(data, base: dict[str, str], wild_for: dict[str, st.SearchStrategy],
             extra: dict[str, st.SearchStrategy]) -> list[str]:
    """``base`` (option -> valid value) with up to two options replaced by wild values, and
    up to two options of ``extra`` (not in the base command) added with wild values."""
    args = dict(base)
    for key in data.draw(st.sets(st.sampled_from(sorted(wild_for)), max_size=2), "replaced"):
        args[key] = data.draw(wild_for[key], key)
    if extra:
        for key in data.draw(st.sets(st.sampled_from(sorted(extra)), max_size=2), "added"):
            args[key] = data.draw(extra[key], key)
    argv: list[str] = []
    for key, v in args.items():
        if key.startswith("<"):  # positional
            argv.append(v)
        else:
            argv += [key, v]
    return argv


TRAIN_EXTRA = ["--lr", "--kappa", "--c", "--delta0", "--pqr-eps", "--beta", "--adam-eps",
               "--gamma", "--eps-start", "--eps-end", "--eps-eval", "--memory-size",
               "--start-steps", "--update-interval", "--target-update-interval",
               "--eps-decay-steps", "--iqn-n", "--iqn-k", "--iqn-embedding", "--eval-interval",
               "--eval-episodes", "--checkpoint-interval", "--threads", "--preset",
               "--target-action", "--torso", "--loss-backend", "--device", "--hidden"]


@SETTINGS
@given(data=st.data())
def test_train_never_tracebacks(data, capsys):
    tmp = _tmpdir()
    base = {"train": "train", "--algo": data.draw(st.sampled_from(
        ["qrdqn", "pqr", "dltv", "pdltv", "iqn"])), "--env": "nchain", "--steps": "40",
            "--seed": "0", "--out": str(tmp / "out"), "--n-quantiles": "8",
            "--batch-size": "8", "--start-steps": "10", "--hidden": "16"}
    wild_for = {k: wild for k in base if k not in ("train",)}
    wild_for.update({"--algo": st.one_of(odd_text, wild), "--env": st.one_of(
        st.sampled_from(["CartPole-v1", "Pendulum-v1", "minatar:nope", "atari:Pong:bad",
                         "NoSuch-v0"]), odd_text), "--steps": short_count,
        "--out": odd_out(tmp), "--batch-size": short_count})
    extra = {k: wild for k in TRAIN_EXTRA}
    extra["--env-arg"] = st.builds(lambda k, v: f"{k}={v}", st.sampled_from(
        ["right_modes", "left_modes", "reward_std", "bogus", ""]), wild)
    argv = _command(data, {k.replace("train", "<cmd>"): v for k, v in base.items()},
                    wild_for, extra)
    _run([*argv, "--quiet"], capsys)


@SETTINGS
@given(data=st.data())
def test_lsvi_never_tracebacks(data, capsys):
    tmp = _tmpdir()
    base = {"<cmd>": "lsvi", "--algo": data.draw(st.sampled_from(
        ["sf-lsvi", "lsvi-ucb", "ucbvi", "lsvi-egreedy"])),
            "--mdp": data.draw(st.sampled_from(["riverswim", "random", "linear",
                                                "hard-linear"])),
            "--horizon": "3", "--episodes": "5", "--seed": "0", "--mdp-seed": "0",
            "--out": str(tmp / "out")}
    wild_for = {k: wild for k in base if k != "<cmd>"}
    wild_for.update({"--mdp": st.one_of(odd_text, wild), "--out": odd_out(tmp),
                     "--horizon": st.one_of(st.integers(max_value=0),
                                            st.integers(min_value=10**9), odd_text).map(str),
                     "--episodes": short_count})
    extra = {k: wild for k in ["--lam", "--bonus", "--n-moments", "--epsilon", "--delta",
                               "--refresh", "--features", "--projection", "--normalize"]}
    extra["--mdp-arg"] = st.builds(lambda k, v: f"{k}={v}", st.sampled_from(
        ["S", "A", "d", "p", "bogus", ""]), wild)
    _run(_command(data, base, wild_for, extra), capsys)


@SETTINGS
@given(data=st.data())
def test_reproduce_never_tracebacks(data, capsys):
    # Even smoke studies take tens of seconds on a loaded 2-core machine (their own tests run
    # them), so every example here carries at least one bad argument: what is tested is
    # that the refusal comes as one line, whatever else the command says.
    tmp = _tmpdir()
    base = {"<cmd>": "reproduce", "<study>": data.draw(st.sampled_from(
        ["nchain", "sketch-table", "ppl-tabular", "atari", "pong-schedules", "ppl-online"])),
            "--preset": "smoke", "--out": str(tmp / "out"), "--workers": "1"}
    wild_for = {"<study>": odd_text, "--preset": st.one_of(odd_text, wild),
                "--out": odd_out(tmp), "--workers": wild}
    extra = {"--protocol": st.one_of(st.sampled_from(["noops", "sticky"]), odd_text),
             "--games": st.one_of(st.sampled_from(["Pong", "all", "Pong,Nope", ","]), odd_text),
             "--teacher": st.builds(lambda k, v: f"{k}={v}", st.sampled_from(
                 ["beta", "gamma", "eps_mistake", "skip", "equal", "bogus"]), wild)}
    argv = _command(data, base, wild_for, extra)
    # keep it a refusal: a valid preset becomes an unknown one (checked after the study,
    # --workers, --protocol/--games/--teacher and --out, which are drawn wild above)
    i = argv.index("--preset") + 1
    if argv[i] in ("smoke", "quick", "paper"):
        argv[i] = "no-such-preset"
    _run([*argv, "--quiet"], capsys)


@SETTINGS
@given(data=st.data())
def test_data_never_tracebacks(data, capsys):
    # segment counts are drawn invalid only: a valid MetaWorld generation takes minutes
    tmp = _tmpdir()
    base = {"<cmd>": "data", "<source>": "metaworld", "--task": "button-press",
            "--segments": data.draw(st.one_of(st.integers(max_value=0),
                                               st.integers(min_value=10**12),
                                               odd_text).map(str)),
            "--seed": "0", "--out": str(tmp / "out")}
    wild_for = {"<source>": odd_text, "--task": odd_text, "--seed": wild,
                "--out": odd_out(tmp)}
    extra = {k: wild for k in ["--kind", "--pairing", "--labels", "--sigma-p20",
                               "--sigma-p50", "--calibrate-episodes", "--workers",
                               "--segments-per-episode", "--behaviour"]}
    _run([*_command(data, base, wild_for, extra), "--quiet"], capsys)


json_value = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
              st.floats(allow_nan=False), st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=12)


@st.composite
def grid_files(draw) -> bytes:
    """Mostly a valid small grid with one key replaced, sometimes foreign JSON or bytes
    (non-UTF-8 included), sometimes a grid far too large to expand."""
    kind = draw(st.sampled_from(["grid", "grid", "grid", "json", "bytes", "huge"]))
    if kind == "bytes":
        return draw(st.binary(max_size=64)) + b"\xff"
    if kind == "json":
        return json.dumps(draw(json_value)).encode()
    grid = {"algos": ["qrdqn", "pqr"], "envs": ["nchain"], "seeds": [0, 1], "steps": 40,
            "grid": {"*": {"lr": [1e-3, 1e-4]}, "pqr": {"delta0": [10.0]}}}
    if kind == "huge":  # 10^8 settings
        grid["grid"] = {"*": {k: [float(i + 1) for i in range(100)]
                              for k in ("lr", "kappa", "c", "delta0")}}
    else:
        key = draw(st.sampled_from(["algos", "envs", "seeds", "steps", "grid", "preset",
                                    "train_args", "bogus"]))
        grid[key] = draw(st.one_of(json_value, st.just({"*": {"lr": [float("inf")]}}),
                                   st.just({"*": {"device": ["cuda"]}})))
    return json.dumps(grid, allow_nan=True).encode()


@SETTINGS
@given(data=st.data(), grid=grid_files())
def test_sweep_never_tracebacks(data, grid, capsys):
    tmp = _tmpdir()
    path = tmp / "grid.json"
    path.write_bytes(grid)
    base = {"<cmd>": "sweep", "<grid>": str(path), "--out": str(tmp / "out")}
    wild_for = {"<grid>": st.sampled_from([str(tmp), str(tmp / "none.json"), ""]),
                "--out": odd_out(tmp)}
    extra = {k: wild for k in ["--cpus-per-trial", "--gpus-per-trial", "--workers"]}
    _run([*_command(data, base, wild_for, extra), "--dry-run", "--quiet"], capsys)
