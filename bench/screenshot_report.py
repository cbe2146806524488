"""Render an evaluation report (report.html) in headless Chromium and save a PNG screenshot.

Usage:
    .venv/bin/python bench/screenshot_report.py --report artifacts/evaluate/<key>/report.html \
        --out docs/images/report.png
    # no pipeline run at hand: build the tiny demo artifacts, evaluate them, screenshot that report
    .venv/bin/python bench/screenshot_report.py --demo --out docs/images/report.png

Needs Debian's ``chromium`` (``apt-get install -y chromium``) or ``$CHROMIUM``. Exits non-zero when the
page does not render (no PNG, or an empty one). Demo outputs go to bench/out/ (git-ignored).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def find_chromium() -> str:
    for name in (os.environ.get("CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and shutil.which(name):
            return shutil.which(name)  # type: ignore[return-value]
    sys.exit("no chromium found: apt-get install -y chromium, or set $CHROMIUM")


def screenshot(html: Path, out: Path, width: int = 1280, height: int = 2400, timeout_s: int = 120) -> Path:
    """Screenshot ``html`` (a local file) to ``out`` with headless Chromium; returns ``out``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as profile:
        cmd = [
            find_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
            f"--user-data-dir={profile}", f"--screenshot={out.resolve()}", f"--window-size={width},{height}",
            html.resolve().as_uri(),
        ]
        subprocess.run(cmd, check=True, timeout=timeout_s, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if not out.is_file() or out.stat().st_size < 10_000:
        sys.exit(f"chromium wrote no usable screenshot at {out}")
    return out


def build_demo_report(workdir: Path) -> Path:
    """Evaluate the demo artifacts (tests/kept_lib/evaluation/_demo_artifacts.py, the tests' fixture builder)
    and return the report path."""
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "tests" / "kept_lib" / "evaluation"))
    from _demo_artifacts import build_demo_artifacts
    from kept_lib.evaluation.config import BaselinesConfig, EvaluateConfig
    from kept_lib.evaluation.stage import run_baselines_stage, run_evaluate_stage
    from kept_lib.engine.stage_api import ArtifactView, StageContext

    if workdir.exists():
        shutil.rmtree(workdir)
    views = build_demo_artifacts(workdir, n_test=8, n_finetune=60)
    bdir = workdir / "baselines" / "demo-baselines"
    bdir.mkdir(parents=True)
    s = run_baselines_stage(StageContext("baselines", BaselinesConfig(), {"clips": views["clips"], "retrieve": views["retrieve"]},
                                         bdir, show_progress=False))
    views["baselines"] = ArtifactView("baselines", "demo-baselines", bdir, {"summary": s})
    edir = workdir / "evaluate" / "demo-evaluate"
    edir.mkdir(parents=True)
    run_evaluate_stage(StageContext("evaluate", EvaluateConfig(n_report_clips=3), views, edir, show_progress=False))
    return edir / "report.html"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report", type=Path, help="report.html to render")
    ap.add_argument("--demo", action="store_true", help="build and render the demo report instead")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "report.png")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=2400)
    args = ap.parse_args()
    if args.demo == (args.report is not None):
        ap.error("give exactly one of --report or --demo")
    html = build_demo_report(ROOT / "bench" / "out" / "report_demo") if args.demo else args.report
    print(screenshot(html, args.out, args.width, args.height))


if __name__ == "__main__":
    main()
