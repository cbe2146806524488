"""Triple-stage LoRA fine-tuning (paper §3.4): Stage A spatial VQA, Stage B surround view, Stage C front view + RAG.

Entry points: ``kept_lib.finetune.stage.run_stage_a / run_stage_b / run_stage_c``. See docs/finetune.md.
"""
