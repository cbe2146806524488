"""Knowledge base: clip embeddings, k-means + per-cluster HNSW retrieval, and the kb / retrieve stages.

Modules: ``config`` (KBConfig, RetrieveConfig), ``kmeans`` (cosine partition), ``searcher`` (the ``Searcher``
protocol the four Table 5 strategies share), ``exact`` / ``hnsw`` / ``clustered`` (brute force, one HNSW
graph, k-means cells with brute force or one graph per cell), ``strategies`` (build or load one by name),
``index`` (KnowledgeBase, save/load with checksums), ``benchmark`` (latency / recall table), ``tables`` (the
embeddings, clips and neighbours parquet files), ``embedding`` (embedding the clips subsets, sharded or not),
``build`` (the k-means partition and each strategy's index), ``retrieval`` (which index answers, top-K per
clip, the benchmark on a kb), ``stage`` (the adapters ``run_kb_stage`` and ``run_retrieve_stage``).
See docs/kb.md.
"""
