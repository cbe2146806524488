"""Knowledge base: clip embeddings, k-means + per-cluster HNSW retrieval, and the kb / retrieve stages.

Modules: ``config`` (KBConfig, RetrieveConfig), ``kmeans`` (cosine partition), ``strategies`` (the four
Table 5 searchers behind one ``Searcher`` protocol), ``index`` (KnowledgeBase, save/load with checksums),
``benchmark`` (latency / recall table), ``synthetic`` (clustered unit vectors), ``stage`` (stage entry points).
See docs/kb.md.
"""
