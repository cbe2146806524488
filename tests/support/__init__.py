"""What tests and benches share but the library does not ship: importable as ``tests.support`` from the repo root
(``python -m pytest`` and the bench scripts put it on ``sys.path``).

- ``vlm_standin``: random-weight stand-ins with the file layout of the published Qwen2-VL-2B / Qwen2.5-VL-3B
  checkpoints (``python -m tests.support.vlm_standin OUT_DIR``)
- ``kb_vectors``: clustered unit vectors of low intrinsic dimension, the KB tests' and benchmark's embeddings
"""
