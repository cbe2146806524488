"""The vision-language half of KEPT: backbone, prompts, output contract, constrained decoding, prediction.

Modules: ``stage`` (the backbone and predict stage adapters), ``config`` (VLMConfig, PredictConfig),
``backbone`` (device, checkpoint checks, load_vlm), ``tiny_vlm`` (the tiny Qwen2-VL), ``graft`` (a GGUF LM
such as SmolLM2-135M grafted onto a Qwen2-VL), ``tokenizer`` (tiny
tokenizer, chat template), ``images`` (load_image), ``caches`` (image / pixel / vision-feature LRU caches),
``scene_inputs`` (SceneInputs from a clip row), ``prompts`` (build_messages, the prompt text),
``chat_encoding`` (encode_batch), ``contract`` (format / parse the JSON trajectory), ``constrained`` (the
logits processor), ``exemplars`` (choose_exemplars), ``predict`` (Predictor, batched generation),
``prediction_table`` (predictions.parquet). Heavy imports (torch, transformers) happen inside the modules
that need them. The stand-in checkpoints of the published models are test support (tests/support/vlm_standin.py).
"""
