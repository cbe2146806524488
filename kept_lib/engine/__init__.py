"""The pipeline engine: how stages are declared, planned, cached, run and traced; it knows no stage of KEPT.

- ``stage_api``: ``@stage`` (declare a stage function) and ``StageContext`` (what a stage function receives)
- ``dag``: a pipeline's DAG function, tracing, planning keys, running one planned stage
- ``store``: the content-addressed artifact store (``ArtifactStore``), composed of ``artifact_keys`` (keys and
  digests), ``manifest`` (its schema, written signed and read checked), ``artifact_checks`` (whole? trusted?),
  ``artifact_writes`` (atomic commit, quarantine), ``key_locks`` (per-key locks, the signals that end a wait),
  ``store_files`` (the folders, never through a planted link), ``store_errors``; ``hashcache``: its verified reads
- ``codeversion``: the code version in every key (a stage function's normalised code and its imports);
  ``code_digest_cache``: what it reads from each source file, cached per user by the file's sha256
- ``config_loading``: typed config from YAML files and ``key=value`` overrides; ``run_config``: the ``store`` and
  ``run`` sections every pipeline has (``StoreConfig``, ``RunConfig``); ``config_types``: bounded field types
- ``execute``: the one executor of every run (the walk, force, the run record, the stage lines), its local backend
- ``lineage``: run records and parent trees; ``garbage``: ``kept gc``
- ``parallel``, ``progress``: sharding a stage's work; progress bars
"""
