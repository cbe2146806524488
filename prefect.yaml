# Prefect deployments for KEPT: the whole pipeline, any one stage (named by a parameter), and the ablations.
#
# Offline, `kept run` calls these flows directly and needs none of this. For a team server:
#   prefect server start                                   # binds 127.0.0.1 by default
#   export PREFECT_API_URL=http://127.0.0.1:4200/api
#   prefect work-pool create kept-process --type process
#   prefect work-pool create kept-gpu --type process       # started on the GPU machines
#   prefect --no-prompt deploy --all
#   prefect worker start --pool kept-process               # and `--pool kept-gpu` on a GPU host
#   prefect deployment run kept-pipeline/pipeline --param 'overrides=["encoder.epochs=50"]'
#   prefect deployment run kept-stage/stage --param stage=clips --param upstream=reuse
# The artifact store must be on a filesystem every worker sees (KEPT_ARTIFACTS on each worker); a deployment run
# that names no store refuses to start; see docs/scale-out.md (and its "dead runs" section for heartbeats).
name: kept
prefect-version: 3.9.4
build: null
push: null
# Resolved on the worker when a flow run starts (not frozen at deploy time): $KEPT_REPO there, else the checkout
# of the kept package the worker runs (flows/deploy_steps.py); Prefect's own step then enters that folder.
pull:
  - flows.deploy_steps.kept_checkout:
      id: checkout
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ checkout.directory }}"

definitions:
  work_pools:
    cpu: &cpu_pool {name: kept-process, work_queue_name: default, job_variables: {}}
    gpu: &gpu_pool {name: kept-gpu, work_queue_name: default, job_variables: {}}
  parameters:
    default: &default_params {config_files: [], overrides: []}
    stage: &stage_params {config_files: [], overrides: [], force: false, upstream: compute}  # and stage: NAME, given at run time

deployments:
  # The trigger walks the DAG and sends each stage that is not stored to `stage` or `stage-gpu` (run.stage_deployments),
  # waiting on each; it computes nothing itself, so it sits on the CPU pool.
  - name: pipeline
    description: The whole KEPT DAG, each stage on the pool that fits it (CPU or GPU), the shared store as the hand-over.
    entrypoint: flows/pipeline.py:kept_pipeline
    parameters: {config_files: [], overrides: [], force: [], until: null, dispatch: deployments}
    work_pool: *cpu_pool
  - name: pipeline-one-process
    description: The whole KEPT DAG in one flow run on one GPU worker (no dispatch).
    entrypoint: flows/pipeline.py:kept_pipeline
    parameters: {config_files: [], overrides: [], force: [], until: null, dispatch: local}
    work_pool: *gpu_pool
  # Any one stage, named at run time (--param stage=NAME; `kept plan` lists the DAG's): a new stage needs no line here.
  - name: stage
    description: Rerun one stage (--param stage=NAME) on its cached parents on a CPU worker, e.g. dataset, split, clips, retrieve, baselines, evaluate.
    entrypoint: flows/stage_flow.py:stage_flow
    parameters: *stage_params
    work_pool: *cpu_pool
  - name: stage-gpu
    description: Rerun one stage (--param stage=NAME) on its cached parents on a GPU worker, e.g. encoder, kb, pretrain, stage_a, stage_b, stage_c, predict.
    entrypoint: flows/stage_flow.py:stage_flow
    parameters: *stage_params
    work_pool: *gpu_pool
  - name: ablation-stages
    description: Table 3 - Stage A / Stage B on or off.
    entrypoint: flows/ablations.py:ablation_flow
    parameters: {ablation: stages, config_files: [], overrides: []}
    work_pool: *gpu_pool
  - name: ablation-top-k
    description: Table 4 - K retrieved exemplars at inference, K in ablations.top_ks (default 0..4).
    entrypoint: flows/ablations.py:ablation_flow
    parameters: {ablation: top_k, config_files: [], overrides: []}
    work_pool: *gpu_pool
  - name: ablation-retrieval
    description: Table 5 - retrieve.strategy = exact, k-means, HNSW, k-means + HNSW (ablations.retrieval_strategies) on one kb artifact.
    entrypoint: flows/ablations.py:ablation_flow
    parameters: {ablation: retrieval, config_files: [], overrides: []}
    work_pool: *gpu_pool
  - name: ablation-encoder
    description: Table 6 - spatial-only / frequency-only / full TFSF encoder (ablations.encoder_variants).
    entrypoint: flows/ablations.py:ablation_flow
    parameters: {ablation: encoder, config_files: [], overrides: []}
    work_pool: *gpu_pool
  - name: ablation-backbones
    description: >-
      Table 7 - local Qwen2-VL / Qwen2.5-VL checkpoints: name them in ablations.backbones of a config file, or
      --param 'overrides=["ablations.backbones=[/models/Qwen2-VL-2B-Instruct,/models/Qwen2.5-VL-3B-Instruct]"]'.
    entrypoint: flows/ablations.py:ablation_flow
    parameters: {ablation: backbones, config_files: [], overrides: []}
    work_pool: *gpu_pool
