"""What the two training loops (kept_lib.video_encoder.train, kept_lib.finetune.train) share.

- ``checkpoints``: the one resumable checkpoint format (``save_checkpoint``, ``newest_checkpoint``, ...) and
  ``save_safetensors`` (a file's bytes depend only on its tensors)
- ``loader``: ``prepared``, training batches computed ahead of the step by worker processes, in order
- ``lr_schedule``: the one learning-rate schedule (``lr_scheduler``: warm-up, then cosine, linear or constant)
"""
