"""``kept``'s command line: ``key=value`` overrides may follow options, anything else unknown is an error."""

from __future__ import annotations

import pytest

from flows.cli import parse_cli


def test_overrides_after_an_option_of_a_subcommand_with_a_positional():
    args = parse_cli(["ablate", "top_k", "--config", "f.yaml", "predict.subset=val", "-c", "g.yaml", "kb.seed=3"])
    assert (args.ablation, args.config, args.overrides) == ("top_k", ["f.yaml", "g.yaml"],
                                                            ["predict.subset=val", "kb.seed=3"])
    args = parse_cli(["ablate", "top_k", "retrieve.top_k=4", "--config", "f.yaml"])  # the old place still works
    assert args.overrides == ["retrieve.top_k=4"]


def test_run_keeps_its_overrides_in_order():
    args = parse_cli(["run", "encoder.epochs=2", "--until", "kb", "kb.seed=3"])
    assert (args.until, args.overrides) == ("kb", ["encoder.epochs=2", "kb.seed=3"])


@pytest.mark.parametrize("argv", [["run", "--confg", "x.yaml"], ["artifacts", "a=b"],
                                  ["ablate", "top_k", "--config", "f.yaml", "notanoverride"]])
def test_unknown_arguments_exit_2_naming_them(argv, capsys):
    with pytest.raises(SystemExit) as e:
        parse_cli(argv)
    assert e.value.code == 2 and "unrecognized arguments" in capsys.readouterr().err


def test_store_is_accepted_before_or_after_the_subcommand():
    assert parse_cli(["--store", "a", "show", "evaluate"]).store == "a"
    assert parse_cli(["show", "evaluate", "--store", "b"]).store == "b"
    assert parse_cli(["--store", "a", "plan"]).store == "a"  # a subcommand without it keeps the top-level value
    assert parse_cli(["plan"]).store is None


def test_show_and_lineage_take_config_and_overrides_like_plan():
    args = parse_cli(["show", "evaluate", "-c", "f.yaml", "predict.top_k=2", "--json"])
    assert (args.artifact, args.config, args.overrides, args.json) == ("evaluate", ["f.yaml"], ["predict.top_k=2"], True)
    args = parse_cli(["lineage", "evaluate", "predict.top_k=2", "--config", "f.yaml", "kb.seed=1"])
    assert (args.target, args.config, args.overrides) == ("evaluate", ["f.yaml"], ["predict.top_k=2", "kb.seed=1"])
