"""Where steps run: on this machine (default), or one Kubernetes pod per step.

``KNEENAV_DEPLOYMENT=k8s`` selects the maintained Dagster route for a cluster: the Helm chart's
``K8sRunLauncher`` starts each run in a pod, and ``k8s_job_executor`` starts each step in its own
pod (``deploy/helm/values.yaml``, README "Running on Kubernetes"). Every asset carries its pod's
resources as ``dagster-k8s/config`` op tags; they do nothing on one machine. The training and
inference steps request one ``nvidia.com/gpu`` each and share the ``gpu`` concurrency pool, so the
daemon never starts more GPU steps than the pool's limit (set in the Helm values), whatever the
executor.

The sizes below are for a full-size session (1920x1080 color, ~10 min at 10 fps after
subsampling), from the per-step peaks that ``kneenav bench throughput`` measures; see the
README's sizing table.
"""

from __future__ import annotations

import os

DEPLOYMENTS = ("local", "k8s")
GPU_POOL = "gpu"

# Steps that run a network: training, label propagation, and inference over every frame.
GPU_ASSETS = ("propagated_labels", "segmentation_search", "segmentation_model", "bone_masks", "landmark_model",
              "landmark_predictions")

# (cpu request, memory request/limit) per step kind
# measured peaks at 640x360 (kneenav bench throughput): 0.2-0.9 GB per step, flat in the number of
# frames; full resolution multiplies the pixel buffers ~9x. GPU: training at the full configuration.
_SIZES = {"gpu": ("4", "16Gi"), "cpu_heavy": ("2", "4Gi"), "light": ("1", "1Gi")}
_CPU_HEAVY = ("frames", "inpainted_frames", "bone_point_clouds", "bone_registrations", "landmark_labels",
              "session_report", "registration_evaluation", "marker_poses")


def deployment() -> str:
    value = os.environ.get("KNEENAV_DEPLOYMENT", "local")
    if value not in DEPLOYMENTS:
        from ..lib.errors import KneeNavError

        raise KneeNavError(f"KNEENAV_DEPLOYMENT={value!r}: expected one of {', '.join(DEPLOYMENTS)}")
    return value


def step_k8s_config(asset: str) -> dict:
    """The ``dagster-k8s/config`` of an asset's step pod: requests, limits, GPU where it needs one."""
    kind = "gpu" if asset in GPU_ASSETS else "cpu_heavy" if asset in _CPU_HEAVY else "light"
    cpu, memory = _SIZES[kind]
    limits = {"memory": memory}
    if kind == "gpu":
        limits["nvidia.com/gpu"] = "1"
    return {"container_config": {"resources": {"requests": {"cpu": cpu, "memory": memory}, "limits": limits}},
            # GPU nodes are usually tainted so that only GPU work lands on them
            **({"pod_spec_config": {"tolerations": [{"key": "nvidia.com/gpu", "operator": "Exists",
                                                     "effect": "NoSchedule"}]}} if kind == "gpu" else {})}


def asset_kwargs(asset: str) -> dict:
    """``op_tags`` (and ``pool`` for GPU steps) to pass to ``@asset`` for the asset named ``asset``."""
    kwargs = {"op_tags": {"dagster-k8s/config": step_k8s_config(asset)}}
    if asset in GPU_ASSETS:
        kwargs["pool"] = GPU_POOL
    return kwargs


def cluster_executor():
    """The executor of ``KNEENAV_DEPLOYMENT=k8s``: one Kubernetes Job per step."""
    from dagster_k8s import k8s_job_executor

    # the image, namespace, data volume and env come from the run launcher's config (Helm values)
    return k8s_job_executor.configured({"max_concurrent": 8}, name="kneenav_k8s_executor")


# what every step process imports: loaded once by the forkserver, then forked per step; the thread
# budget first, before the libraries that size their pools when they load. Then the instance's
# sqlite storage (with SQLAlchemy and Alembic: about 0.7 s that every step process imported again
# to open the instance, measured by cProfile in the step processes of a demo run), the readers
# the IO manager and the recording use, and the stages' modules that the asset bodies import
PRELOAD_MODULES = ("kneenav_pipeline.defs.step_threads", "kneenav_pipeline.definitions", "torch", "open3d", "cv2",
                   "pandas", "pyarrow.parquet", "pyarrow.dataset", "scipy.spatial", "trimesh",
                   "dagster._core.storage.sqlite_storage", "upath", "fsspec", "rosbags.highlevel",
                   "kneenav_pipeline.lib.recording", "kneenav_pipeline.lib.registration.pipeline",
                   "kneenav_pipeline.lib.registration.session", "kneenav_pipeline.lib.segmentation.stages",
                   "kneenav_pipeline.lib.landmarks.stages")


def local_executor():
    """The executor on one machine: Dagster's multiprocess executor with the ``forkserver`` start
    method and :data:`PRELOAD_MODULES`. Under the default ``spawn`` each step process imports
    Dagster, torch and Open3D afresh (about 2.7 s a step, ``kneenav bench throughput``), which made
    it slower than the in-process executor on 2 cores; a forked step starts with them loaded.
    ``$KNEENAV_START_METHOD=spawn`` gives Dagster's default back (the bench's baseline)."""
    from dagster import multiprocess_executor

    method = os.environ.get("KNEENAV_START_METHOD", "forkserver")
    if method not in ("forkserver", "spawn"):
        from ..lib.errors import KneeNavError

        raise KneeNavError(f"KNEENAV_START_METHOD={method!r}: expected forkserver or spawn")
    start = {"forkserver": {"preload_modules": list(PRELOAD_MODULES)}} if method == "forkserver" else {"spawn": {}}
    return multiprocess_executor.configured({"start_method": start}, name="kneenav_local_executor")

