"""The vision-language half of KEPT: backbone, prompts, output contract, constrained decoding, prediction.

Modules: ``config`` (VLMConfig, PredictConfig), ``backbone`` (device, tiny Qwen2-VL, load_vlm, backbone
stage), ``tokenizer`` (tiny tokenizer, chat template), ``prompts`` (SceneInputs, build_messages, encoding),
``contract`` (format / parse the JSON trajectory), ``constrained`` (the logits processor), ``predict``
(the predict stage). Heavy imports (torch, transformers) happen inside the modules that need them.
"""
