#!/usr/bin/env bash
# Issue 17's seeded ablations on the embedded default (paper Tables 3 and 4, direction only), then the
# results files with their spread over seeds 0, 1, 2. Run from a checkout whose ./artifacts holds (or will
# hold) the default run; every run below reuses whatever its overrides do not reach.
#
#   bench/seed_ablations.sh            # ~55 min on a 2-core machine from an empty store (2026-12-18)
#
# Writes docs/results.json (+ the README block), docs/ablation-top_k0.json, docs/ablation-top_k0_trained.json
# (Stage C trained and run with K = 0: Table 4's K = 0 without the train / inference mismatch), docs/ablation-stage_c_only.json,
# docs/ablation-number_choice_{token,median}.json (the paper's decoding and our other variant, the same models),
# docs/ablation-head_trained.json (Stages A-C also training the tied output head, decoded by the most likely
# token: the default before lever (n) of docs/finetune.md), and prints each seed's unconstrained parse rate.
set -euo pipefail
cd "$(dirname "$0")/.."
KEPT=${KEPT:-.venv/bin/kept}
PYTHON=${PYTHON:-.venv/bin/python}
seeds() {  # seed 0 = the default config (kb.seed is 42 there); else kept_lib.results.seed_overrides($1)
  [ "$1" = 0 ] && return 0
  $PYTHON -c "import sys; from kept_lib.results import seed_overrides; print(' '.join(seed_overrides(int(sys.argv[1]))))" "$1"
}
STAGE_C_ONLY="stage_a.enabled=false stage_b.enabled=false"   # Table 3: Stage C alone
TOP_K0="predict.top_k=0"                                      # Table 4: no exemplar at inference (Stage C trained with K=2)
TOP_K0_TRAINED="stage_c.top_k=0 predict.top_k=0"             # Table 4's K = 0 with a Stage C trained without exemplars too
TOKEN="predict.number_choice=token"                           # the paper's decoding: each number its most likely token
MEDIAN="predict.number_choice=median"                         # our other decoding variant (docs/vlm.md)
HEAD_FULL='{vision_tower: frozen, merger: frozen, language_model: lora, lm_head: full}'
HEAD_TRAINED=("stage_a.trainable=$HEAD_FULL" "stage_b.trainable=$HEAD_FULL" "stage_c.trainable=$HEAD_FULL" "$TOKEN")
for s in 0 1 2; do  # the whole pipeline per seed (the encoder trains on both cores: run these alone)
  $KEPT run $(seeds $s)
done
for s in 0 1 2; do  # the variants: predict + evaluate, or Stage(s) + predict + evaluate
  $KEPT run $(seeds $s) $TOP_K0
  $KEPT run $(seeds $s) $TOP_K0_TRAINED
  $KEPT run $(seeds $s) $STAGE_C_ONLY
  $KEPT run $(seeds $s) $TOKEN
  $KEPT run $(seeds $s) $MEDIAN
  $KEPT run $(seeds $s) "${HEAD_TRAINED[@]}"
  # the grammar off (which needs the model's own tokens): how often it had to repair
  $KEPT run --until predict $(seeds $s) predict.constrained=false $TOKEN
  $KEPT show predict $(seeds $s) predict.constrained=false $TOKEN | grep -E "\"parse_rate\"|\"failures\""
done
$KEPT results --out docs/results.json --readme README.md --seeds 1,2
$KEPT results --out docs/ablation-top_k0.json --seeds 1,2 $TOP_K0
$KEPT results --out docs/ablation-top_k0_trained.json --seeds 1,2 $TOP_K0_TRAINED
$KEPT results --out docs/ablation-stage_c_only.json --seeds 1,2 $STAGE_C_ONLY
$KEPT results --out docs/ablation-number_choice_token.json --seeds 1,2 $TOKEN
$KEPT results --out docs/ablation-number_choice_median.json --seeds 1,2 $MEDIAN
$KEPT results --out docs/ablation-head_trained.json --seeds 1,2 "${HEAD_TRAINED[@]}"
