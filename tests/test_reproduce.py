"""The one-command reproduction, in --quick mode: every figure's rows, files and plots appear, and
the table's numbers are the ones in the per-run results."""

from __future__ import annotations

import csv
import json
import math

import pytest

from etc_gym.cli import main as cli_main
from etc_gym.experiments.reproduce import main, reproduce


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    return out, reproduce(out, quick=True, workers=1)


@pytest.mark.slow
def test_quick_reproduction_writes_table_numbers_and_figures(quick):
    out, summary = quick
    figures = {row["figure"] for row in summary["rows"]}
    assert any("Example1" in f for f in figures) and any("Example_2" in f for f in figures)
    assert any("MIP" in f for f in figures)
    for name in ("reproduction.json", "reproduction.csv"):
        assert (out / name).exists()
    data = json.loads((out / "reproduction.json").read_text())
    assert data["quick"] is True and len(data["rows"]) == len(summary["rows"])
    rows = list(csv.reader((out / "reproduction.csv").open()))
    assert rows[0] == ["figure", "quantity", "paper", "ours", "note"]
    assert len(rows) == len(summary["rows"]) + 1
    # every figure named in the summary exists, is a PNG, and is not an empty canvas; no other
    # PNG is left in the folder unnamed
    assert summary["figures"] and data["figures"] == summary["figures"]
    assert len(set(summary["figures"])) == len(summary["figures"])
    for fig in summary["figures"]:
        path = out / fig
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig
        assert path.stat().st_size > 5000, fig  # a real plot, not an empty canvas
    assert {p.name for p in out.rglob("*.png")} == set(summary["figures"])
    # every run of the table is on disk
    assert {p.stem for p in (out / "runs").glob("*.json")} == {k.replace("^", "") for k in summary["runs"]}
    assert not list(out.rglob("*.tmp*"))
    # the paper's values sit beside ours
    by_quantity = {r["quantity"]: r for r in summary["rows"]}
    assert by_quantity["MIETs (min inter-event time, 10 starts)"]["paper"] == "30.3 ms"
    assert by_quantity["mean inter-event time, h^a_3, P2"]["paper"] == "0.2014 s"


def test_table_values_come_from_the_runs(quick):
    out, summary = quick
    runs = summary["runs"]
    miet = runs["ex1_event"]["aggregate"]["inter_event_min"]
    row = next(r for r in summary["rows"] if r["quantity"].startswith("MIETs (min"))
    assert row["ours"] == f"{1e3 * miet:.1f} ms"
    # the time-triggered comparison ran at period MIETs
    assert math.isclose(runs["ex1_time"]["policy"]["period"], miet)
    assert (out / "runs" / "ex1_event.json").exists()


def test_cli_rejects_bad_workers(capsys, tmp_path):
    argv = ["--workers", "0", "--out", str(tmp_path / "never")]
    with pytest.raises(SystemExit) as exit_info:  # the subcommand's own parser exits (argparse)
        main(argv)
    assert exit_info.value.code == 2
    assert cli_main(["reproduce", *argv]) == 2  # the command line returns the exit code
    err = capsys.readouterr().err
    assert err.count("error:") == 2 and "--workers" in err
    assert not (tmp_path / "never").exists()


def test_cli_writes_the_table_without_plots(tmp_path, capsys):
    out = tmp_path / "noplots"
    assert cli_main(["reproduce", "--quick", "--workers", "1", "--no-plots", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    data = json.loads((out / "reproduction.json").read_text())
    assert data["quick"] is True and data["figures"] == [] and not list(out.rglob("*.png"))
    assert all(row["quantity"] in printed for row in data["rows"])


def test_an_output_that_is_a_file_or_unwritable_is_refused_before_any_work(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for out in (a_file, a_file / "sub"):
        assert cli_main(["reproduce", "--quick", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "error:" in err and str(a_file) in err
    assert a_file.read_text() == "x"
