"""Every command against every class of bad input: exit code 2, one line naming the option or
the path, no traceback and nothing written (issue 21).

The read-only cases run the CLI in a subprocess without the capabilities that let root ignore
file permissions (CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH): the tests run as root, and as root a
0555 directory is writable, so the cases would test nothing. (Dropping to uid 65534 is not
possible here: the interpreter lives under /root, which is 0700.)
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from _data_helpers import episode, scenario
from cocarry.data.dataset import add_episode, write_manifest
from cocarry.data.episode import save_episode
from cocarry.ui import cli

SRC = Path(cli.__file__).resolve().parents[2]
PROTOCOL = str(resources.files("cocarry") / "studies" / "turing.yaml")
DROP_DAC = ["setpriv", "--bounding-set=-dac_override,-dac_read_search"]


@pytest.fixture(scope="module")
def ctx(tmp_path_factory) -> dict[str, Path]:
    """A small dataset, an episode file, a plain file, a writable and a read-only directory."""
    root = tmp_path_factory.mktemp("bad_input")
    ds = root / "ds"
    for split, n in (("train", 3), ("val", 1), ("test_holdout", 2)):
        for i in range(n):
            add_episode(ds, split, episode(60, seed=i, sc=scenario()))
    write_manifest(ds, seed=0)
    ep = save_episode(episode(30, seed=7), root / "ep.npz")
    (root / "plain.txt").write_text("not a directory\n")
    (root / "ok").mkdir()
    (root / "ro").mkdir()
    os.chmod(root / "ro", 0o555)
    return {
        "root": root,
        "ds": ds,
        "ep": ep,
        "file": root / "plain.txt",
        "ok": root / "ok",
        "ro": root / "ro",
        "dir": root / "ok",
    }


def tree(root: Path) -> dict[str, float]:
    return {str(p.relative_to(root)): p.stat().st_mtime for p in sorted(root.rglob("*"))}


def run_inprocess(argv: list[str], capsys) -> tuple[int, str]:
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # the parser's own checks (cocarry.ui.args)
        code = exc.code
    return code, capsys.readouterr().err


def assert_clean_error(code: int, err: str, *names: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err
    message = [line for line in err.splitlines() if "error:" in line]
    assert len(message) == 1, err  # one line, after argparse's usage
    for name in names:
        assert name in message[0], (name, message[0])


def fill(argv: list[str], c: dict[str, Path]) -> list[str]:
    return [str(a).format(**{k: str(v) for k, v in c.items()}) for a in argv]


def idle_sweep(out: Path, summary: Path, episodes: int, max_steps: int | None = None) -> list[str]:
    """``eval teams`` of two idle partners on training maps: a sweep that writes but costs
    nothing."""
    steps = [] if max_steps is None else ["--max-steps", str(max_steps)]
    return [
        *("eval", "teams", "--robot", "idle", "--human", "idle", "--maps", "train"),
        *("--episodes", str(episodes), *steps, "--out", str(out), "--json", str(summary)),
    ]


# Every command that writes, with the option that names its output. {out} is replaced by a
# path inside the directory under test.
OUTPUTS = [
    ("showcase", ["showcase", "--out", "{out}"], "--out", "dir"),
    ("data build", ["data", "build", "--out", "{out}", "--seed", "0", "--quick"], "--out", "dir"),
    ("data info --plot", ["data", "info", "{ds}", "--plot", "{out}"], "--plot", "file"),
    ("data replay --gif", ["data", "replay", "{ep}", "--gif", "{out}"], "--gif", "file"),
    (
        "data import-reference",
        ["data", "import-reference", "{ep}", "--out", "{out}"],
        "--out",
        "dir",
    ),
    (
        "data export-minari",
        [
            "data",
            "export-minari",
            "{ds}",
            "--split",
            "train",
            "--id",
            "cocarry/t-v0",
            "--root",
            "{out}",
        ],
        "--root",
        "dir",
    ),
    (
        "data load-minari",
        ["data", "load-minari", "--id", "cocarry/t-v0", "--root", "{ok}", "--out", "{out}"],
        "--out",
        "dir",
    ),
    (
        "study run",
        ["study", "run", "--protocol", PROTOCOL, "--participant", "p01", "--out", "{out}"],
        "--out",
        "dir",
    ),
    ("study analyze", ["study", "analyze", "{ok}", "--out", "{out}"], "--out", "dir"),
    ("train", ["train", "--data", "{ds}", "--out", "{out}", "--epochs", "1"], "--out", "dir"),
    (
        "eval plans --json",
        [
            "eval",
            "plans",
            "--data",
            "{ds}",
            "--split",
            "test_holdout",
            "--sources",
            "rrt",
            "--json",
            "{out}",
        ],
        "--json",
        "file",
    ),
    (
        "eval plans --figure",
        [
            "eval",
            "plans",
            "--data",
            "{ds}",
            "--split",
            "test_holdout",
            "--sources",
            "rrt",
            "--json",
            "{ok}/p.json",
            "--figure",
            "{out}",
        ],
        "--figure",
        "file",
    ),
    (
        "eval teams --out",
        [
            "eval",
            "teams",
            "--robot",
            "idle",
            "--human",
            "idle",
            "--maps",
            "train",
            "--episodes",
            "1",
            "--out",
            "{out}",
            "--json",
            "{ok}/h.json",
        ],
        "--out",
        "dir",
    ),
    (
        "eval teams --json",
        [
            "eval",
            "teams",
            "--robot",
            "idle",
            "--human",
            "idle",
            "--maps",
            "train",
            "--episodes",
            "1",
            "--out",
            "{ok}/h",
            "--json",
            "{out}",
        ],
        "--json",
        "file",
    ),
    (
        "eval likeness --json",
        ["eval", "likeness", "{ds}/test_holdout", "--reference", "{ds}/train", "--json", "{out}"],
        "--json",
        "file",
    ),
    ("reproduce", ["reproduce", "--quick", "--out", "{out}"], "--out", "dir"),
]
IDS = [o[0] for o in OUTPUTS]


def _can_drop_dac(root: Path) -> bool:
    if shutil.which("setpriv") is None:
        return False
    probe = subprocess.run([*DROP_DAC, "touch", str(root / "ro" / "probe")], capture_output=True)
    return probe.returncode != 0 and not (root / "ro" / "probe").exists()


@pytest.mark.parametrize("name, argv, option, kind", OUTPUTS, ids=IDS)
def test_read_only_output_directory(ctx, name, argv, option, kind):
    if os.geteuid() == 0 and not _can_drop_dac(ctx["root"]):
        pytest.skip(
            "running as root and setpriv cannot drop CAP_DAC_OVERRIDE: a read-only directory "
            "would be writable, so this case would test nothing"
        )
    out = ctx["ro"] / ("out" if kind == "dir" else "out.json")
    before = tree(ctx["root"])
    cmd = [*DROP_DAC] if os.geteuid() == 0 else []
    env = {**os.environ, "PYTHONPATH": str(SRC), "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [*cmd, sys.executable, "-m", "cocarry.ui.cli", *fill(argv, {**ctx, "out": out})],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert_clean_error(proc.returncode, proc.stderr, option, str(ctx["ro"]))
    assert "not writable" in proc.stderr
    assert tree(ctx["root"]) == before


def test_a_directory_that_turns_read_only_mid_run_is_a_one_line_error(ctx, tmp_path):
    """The parser cannot foresee everything: an OSError at the write is still one line."""
    if os.geteuid() == 0 and not _can_drop_dac(ctx["root"]):
        pytest.skip("cannot drop CAP_DAC_OVERRIDE as root: the directory would stay writable")
    os.chmod(tmp_path, 0o755)
    (tmp_path / "hil" / "episodes").mkdir(parents=True)
    os.chmod(tmp_path / "hil" / "episodes", 0o555)
    argv = idle_sweep(tmp_path / "hil", tmp_path / "h.json", episodes=1, max_steps=5)
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    proc = subprocess.run(
        [*DROP_DAC, sys.executable, "-m", "cocarry.ui.cli", *argv],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert_clean_error(
        proc.returncode, proc.stderr, str(tmp_path / "hil" / "episodes"), "Permission denied"
    )
    assert not (tmp_path / "h.json").exists() and not list(
        (tmp_path / "hil" / "episodes").iterdir()
    )


@pytest.mark.parametrize("name, argv, option, kind", OUTPUTS, ids=IDS)
def test_wrong_kind_of_output_path(ctx, capsys, name, argv, option, kind):
    """A file where a directory belongs, or a directory where a file belongs."""
    out = ctx["file"] if kind == "dir" else ctx["dir"]
    before = tree(ctx["root"])
    code, err = run_inprocess(fill(argv, {**ctx, "out": out}), capsys)
    assert_clean_error(code, err, option, str(out))
    assert ("not a directory" if kind == "dir" else "is a directory") in err
    assert tree(ctx["root"]) == before


HIL = [
    "eval",
    "teams",
    "--robot",
    "idle",
    "--human",
    "idle",
    "--maps",
    "train",
    "--out",
    "{ok}/h",
    "--json",
    "{ok}/h.json",
]
LIKENESS = ["eval", "likeness", "{ds}/test_holdout", "--reference", "{ds}/train"]
PLANS = [
    "eval",
    "plans",
    "--data",
    "{ds}",
    "--split",
    "test_holdout",
    "--sources",
    "rrt",
    "--json",
    "{ok}/p.json",
]
COUNTS = [
    (HIL, "--episodes"),
    (HIL, "--workers"),
    (HIL, "--seed"),
    (HIL, "--max-steps"),
    (PLANS, "--samples"),
    (PLANS, "--horizon"),
    (PLANS, "--every"),
    (PLANS, "--seed"),
    (PLANS, "--maps"),
    (["data", "build", "--out", "{ok}/b", "--quick", "--seed", "0"], "--workers"),
    (["data", "build", "--out", "{ok}/b", "--quick"], "--seed"),
    (["data", "replay", "{ep}", "--gif", "{ok}/r.gif"], "--every"),
    (["data", "replay", "{ep}", "--gif", "{ok}/r.gif"], "--fps"),
    (["data", "replay", "{ep}", "--gif", "{ok}/r.gif"], "--scale"),
    (["showcase", "--out", "{ok}/s"], "--seed"),
    (["train", "--data", "{ds}", "--out", "{ok}/t"], "--epochs"),
    (["train", "--data", "{ds}", "--out", "{ok}/t"], "--threads"),
    (["train", "--data", "{ds}", "--out", "{ok}/t"], "--seed"),
    (["study", "plan", "--protocol", PROTOCOL, "--participant", "p01"], "--seed"),
    (["reproduce", "--quick", "--out", "{ok}/rep"], "--episodes"),
    (["reproduce", "--quick", "--out", "{ok}/rep"], "--workers"),
    (["reproduce", "--quick", "--out", "{ok}/rep"], "--seed"),
    (LIKENESS, "--folds"),
    (LIKENESS, "--repeats"),
    (LIKENESS, "--seed"),
]
ZERO_OK = {"--seed", "--maps"}  # 0 is a valid seed and a valid number of figure maps
FLOATS = {"--fps", "--scale"}  # 1.5 is valid there


BAD_COUNTS = [
    (argv, option, value)
    for argv, option in COUNTS
    for value in ("0", "-1", "1.5", "many")
    if not (value == "0" and option in ZERO_OK) and not (value == "1.5" and option in FLOATS)
] + [(LIKENESS, "--folds", "1")]  # one fold leaves nothing to hold out


@pytest.mark.parametrize(
    "argv, option, value", BAD_COUNTS, ids=[f"{' '.join(a[:2])} {o} {v}" for a, o, v in BAD_COUNTS]
)
def test_bad_counts_stop_at_the_parser(ctx, capsys, argv, option, value):
    before = tree(ctx["root"])
    code, err = run_inprocess([*fill(argv, ctx), option, value], capsys)
    assert_clean_error(code, err, f"argument {option}", repr(value))
    assert tree(ctx["root"]) == before


WRONG_PARTNERS = [
    ("os:system", "not a partner factory"),
    ("builtins:print", "not a partner factory"),
    ("math:pi", "no callable"),
    ("nope", "unknown partner 'nope'"),
    ("no.such.module:f", "cannot import"),
    ("idle?x=1", "does not take options ['x']"),
    ("sim-human?participant=!!python/name:os.system", "option 'participant'"),
    ("sim-human?participant=[1", "option 'participant': invalid YAML"),
    ("idle?x", "must look like key=value"),
    ("playback", "has none"),
    ("data:/nonexistent/test_holdout", "no such dataset directory /nonexistent"),
    ("data:{ds}/nosuchsplit", "'nosuchsplit' is not a dataset split"),
    (
        "data:{ds}/test_holdout",
        "no demonstration in",
    ),  # its scenarios are not those of --maps train
]


@pytest.mark.parametrize("slot", ["--robot", "--human"])
@pytest.mark.parametrize("spec, message", WRONG_PARTNERS, ids=[s for s, _ in WRONG_PARTNERS])
def test_wrong_partner_specs_fail_before_anything_runs(ctx, capsys, tmp_path, slot, spec, message):
    spec = fill([spec], ctx)[0]
    argv = idle_sweep(tmp_path / "out", tmp_path / "s.json", episodes=2)
    argv[argv.index(slot) + 1] = spec
    code, err = run_inprocess(argv, capsys)
    assert_clean_error(code, err, slot, message)
    assert not list(tmp_path.iterdir())  # no output directory, no summary


def test_os_system_is_never_called(ctx, capsys, tmp_path, monkeypatch):
    called = []
    monkeypatch.setattr(os, "system", lambda *a: called.append(a) or 0)
    argv = [
        "eval",
        "teams",
        "--robot",
        "os:system",
        "--maps",
        "train",
        "--episodes",
        "1",
        "--workers",
        "1",
        "--out",
        str(tmp_path / "o"),
        "--json",
        str(tmp_path / "s.json"),
    ]
    code, err = run_inprocess(argv, capsys)
    assert code == 2 and not called


@pytest.mark.parametrize(
    "argv, path",
    [
        (["maps", "{dir}"], "{dir}: is a directory"),
        (["maps", "{ep}"], "{ep}: not a text file"),
        (["study", "plan", "--protocol", "{dir}", "--participant", "p01"], "{dir}: is a directory"),
        (["study", "plan", "--protocol", "{ep}", "--participant", "p01"], "{ep}: not a text file"),
        (["showcase", "--map-set", "{dir}", "--out", "{ok}/sc"], "{dir}: is a directory"),
        (
            [
                "eval",
                "teams",
                "--robot",
                "idle",
                "--maps",
                "{ep}",
                "--out",
                "{ok}/h2",
                "--json",
                "{ok}/h2.json",
            ],
            "{ep}: not a text file",
        ),
        (
            ["train", "--data", "{ds}", "--out", "{ok}/t", "--config", "{dir}"],
            "{dir}: is a directory",
        ),
        (["eval", "likeness", "{ep}", "--reference", "{ds}/train"], "{ep}: not a directory"),
        (["eval", "likeness", "{ds}/train", "--reference", "{file}"], "{file}: not a directory"),
    ],
    ids=[
        "maps dir",
        "maps binary",
        "protocol dir",
        "protocol binary",
        "showcase dir",
        "hil maps binary",
        "train config dir",
        "likeness runs file",
        "likeness reference file",
    ],
)
def test_wrong_kind_of_input_file(ctx, capsys, argv, path):
    before = tree(ctx["root"])
    code, err = run_inprocess(fill(argv, ctx), capsys)
    assert_clean_error(code, err, fill([path], ctx)[0])
    assert tree(ctx["root"]) == before


def test_corrupt_sweep_cache_is_named_and_redone(ctx, capsys, caplog, tmp_path):
    argv = idle_sweep(tmp_path / "o", tmp_path / "s.json", episodes=3, max_steps=20)
    assert run_inprocess(argv, capsys)[0] == 0
    first = json.loads((tmp_path / "s.json").read_text())
    summary, npz = tmp_path / "o" / "ep-00000.json", tmp_path / "o" / "episodes" / "ep-00001.npz"
    summary.write_text("")  # "Expecting value: line 1 column 1" before
    npz.write_bytes(npz.read_bytes()[:100])  # truncated: was trusted before
    (tmp_path / "o" / "ep-00002.json").write_text("[1, 2]")
    with caplog.at_level(logging.WARNING, logger="cocarry.eval.sweep"):
        code, err = run_inprocess(argv, capsys)
    assert code == 0, err
    assert str(summary) in caplog.text and str(tmp_path / "o" / "ep-00001.json") in caplog.text
    assert str(tmp_path / "o" / "ep-00002.json") in caplog.text
    again = json.loads((tmp_path / "s.json").read_text())
    assert again["episodes"] == 3 and again["per_episode"] == first["per_episode"]
    json.loads(summary.read_text())  # rewritten, whole
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="cocarry.eval.sweep"):
        assert run_inprocess(argv, capsys)[0] == 0
    assert not caplog.text  # all cached and sound now


def test_cached_summary_of_another_sweep_is_still_refused(ctx, capsys, tmp_path):
    argv = idle_sweep(tmp_path / "o", tmp_path / "s.json", episodes=1, max_steps=5)
    assert run_inprocess(argv, capsys)[0] == 0
    code, err = run_inprocess([*argv, "--seed", "4"], capsys)
    assert_clean_error(code, err, str(tmp_path / "o" / "ep-00000.json"), "another sweep")


def test_garbage_manifest_is_called_unreadable(ctx, capsys, tmp_path):
    shutil.copytree(ctx["ds"], tmp_path / "ds")
    (tmp_path / "ds" / "dataset.json").write_bytes(b"\x00garbage")
    code = cli.main(["data", "info", str(tmp_path / "ds")])
    out = capsys.readouterr().out
    assert code == 0 and "unreadable" in out and "(no manifest)" not in out
    assert str(tmp_path / "ds" / "dataset.json") in out


def test_bad_study_records_are_named_by_file(ctx, capsys, tmp_path):
    from cocarry.eval.study import ParticipantStore
    from test_study import protocol, save  # the study tests' own helpers

    p = protocol()
    store = ParticipantStore(tmp_path / "study", "p01")
    plan = store.open(p)
    save(store, p, plan, 1, "robot")
    save(store, p, plan, 2, "human")
    bad = tmp_path / "study" / "p01" / "trial-002.json"
    record = json.loads(bad.read_text())
    record["episode"]["duration_s"] = "long"
    bad.write_text(json.dumps(record))
    code, err = run_inprocess(
        ["study", "analyze", str(tmp_path / "study"), "--out", str(tmp_path / "rep")], capsys
    )
    assert_clean_error(code, err, str(bad), "episode.duration_s")
    assert not (tmp_path / "rep").exists()
    (tmp_path / "study" / "p01" / "plan.json").write_text("[]")
    code, err = run_inprocess(
        ["study", "analyze", str(tmp_path / "study"), "--out", str(tmp_path / "rep")], capsys
    )
    assert_clean_error(
        code, err, str(tmp_path / "study" / "p01" / "plan.json"), "must be a JSON object"
    )


def test_numbers_as_people_write_them(ctx, capsys, tmp_path):
    """YAML 1.1 reads 1e9 as a string; map files and partner options take it as a number."""
    from cocarry.partners.protocol import split_spec
    from cocarry.sim.maps import load_map_set

    assert split_spec("sim-human?population_seed=1e9&x=2.5E-3")[1] == {
        "population_seed": 1e9,
        "x": 0.0025,
    }
    path = tmp_path / "m.yaml"
    path.write_text("TABLE: [[0.2, 0.5, 3.14]]\nGOAL: [0.8, 0.5]\nDT: 5e-2\nWINDOW: [1.2e3, 6e2]\n")
    ms = load_map_set(path)
    assert ms.dt == 0.05 and np.array_equal(ms.window, [1200.0, 600.0])


def test_a_wrong_partner_in_a_study_protocol_names_the_field(ctx, capsys, tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("name: t\nmap_sets: [wall]\nconditions: {a: 'os:system', h: human}\n")
    for argv in (
        ["study", "plan", "--protocol", str(path), "--participant", "p01"],
        [
            "study",
            "run",
            "--protocol",
            str(path),
            "--participant",
            "p01",
            "--out",
            str(tmp_path / "s"),
        ],
    ):
        code, err = run_inprocess(argv, capsys)
        assert_clean_error(code, err, str(path), "conditions.a", "not a partner factory")
    assert not (tmp_path / "s").exists()
