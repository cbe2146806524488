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


@pytest.mark.parametrize("argv", [["run", "--confg", "x.yaml"], ["lineage", "evaluate", "a=b"],
                                  ["ablate", "top_k", "--config", "f.yaml", "notanoverride"]])
def test_unknown_arguments_exit_2_naming_them(argv, capsys):
    with pytest.raises(SystemExit) as e:
        parse_cli(argv)
    assert e.value.code == 2 and "unrecognized arguments" in capsys.readouterr().err
