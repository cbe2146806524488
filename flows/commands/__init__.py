"""The ``kept`` subcommands by topic (flows/cli.py parses the command line and calls one):
run.py (run, ablate, plan, server), inspect.py (show, lineage, artifacts, runs, diff, render-scene),
results.py (results, export-predictions, score), store.py (config, verify, gc); common.py has what they share."""
