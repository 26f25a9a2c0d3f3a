"""The Kubernetes switch, as far as a machine without a cluster can test it: the definitions load
with the k8s executor, and the pod specs rendered from each step's tags carry the GPU limits."""

import subprocess
import sys

import pytest

from kneenav_pipeline.defs.deployment import GPU_ASSETS, GPU_POOL


def test_definitions_load_with_the_k8s_executor(monkeypatch, tmp_path):
    from kneenav_pipeline.definitions import build_definitions

    from dagster import DagsterInstance

    monkeypatch.setenv("KNEENAV_DEPLOYMENT", "k8s")
    defs = build_definitions(str(tmp_path / "data"))
    with DagsterInstance.ephemeral():       # a live defs-state storage (tests/conftest.py explains)
        job = defs.resolve_job_def("session_job")
        assert job.executor_def.name == "kneenav_k8s_executor"
        defs.validate_loadable(defs)
    # and the same module, as the Helm chart's user-code server loads it (workspace.yaml)
    env = {"KNEENAV_DEPLOYMENT": "k8s", "KNEENAV_DATA": str(tmp_path / "data"), "PATH": "/usr/bin:/bin",
           "DAGSTER_HOME": str(tmp_path / "home")}
    (tmp_path / "home").mkdir()
    proc = subprocess.run([sys.executable, "-m", "dagster", "definitions", "validate", "-m",
                           "kneenav_pipeline.definitions"], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stdout[-1500:] + proc.stderr[-1500:]


def test_unknown_deployment_is_a_clear_error(monkeypatch, tmp_path):
    from kneenav_pipeline.definitions import build_definitions
    from kneenav_pipeline.lib.errors import KneeNavError

    monkeypatch.setenv("KNEENAV_DEPLOYMENT", "slurm")
    with pytest.raises(KneeNavError, match="KNEENAV_DEPLOYMENT='slurm': expected one of local, k8s"):
        build_definitions(str(tmp_path / "data"))


def test_the_local_executor_forks_its_steps_from_a_preloaded_forkserver(monkeypatch, tmp_path):
    """Steps start from a forkserver that has imported the pipeline's modules (defs/deployment.py);
    spawn on request; a clear error otherwise. Importable: the forkserver imports each by name."""
    import importlib

    from kneenav_pipeline.defs.deployment import PRELOAD_MODULES, local_executor
    from kneenav_pipeline.lib.errors import KneeNavError

    monkeypatch.delenv("KNEENAV_START_METHOD", raising=False)
    executor = local_executor()
    assert executor.name == "kneenav_local_executor"
    start = executor.config_schema.resolve_config({}).value["config"]["start_method"]
    assert start == {"forkserver": {"preload_modules": list(PRELOAD_MODULES)}}
    for name in PRELOAD_MODULES:
        importlib.import_module(name)
    monkeypatch.setenv("KNEENAV_START_METHOD", "spawn")
    assert local_executor().config_schema.resolve_config({}).value["config"]["start_method"] == {"spawn": {}}
    monkeypatch.setenv("KNEENAV_START_METHOD", "fork")
    with pytest.raises(KneeNavError, match="expected forkserver or spawn"):
        local_executor()


def test_rendered_step_pods_request_gpus_for_training_and_inference():
    from dagster_k8s import DagsterK8sJobConfig, construct_dagster_k8s_job
    from dagster_k8s.job import get_user_defined_k8s_config

    from kneenav_pipeline.definitions import ALL_ASSETS

    job_config = DagsterK8sJobConfig(job_image="kneenav:test", dagster_home="/opt/dagster/dagster_home",
                                     instance_config_map="dagster-instance")
    seen = set()
    for a in ALL_ASSETS:
        (key,) = a.keys
        name = key.to_user_string()
        tags = a.op.tags
        job = construct_dagster_k8s_job(job_config, ["dagster", "api", "execute_step"], f"step-{name}",
                                        get_user_defined_k8s_config(tags))
        pod = job.spec.template.spec
        res = pod.containers[0].resources
        gpu = res.limits.get("nvidia.com/gpu")
        assert res.requests["memory"] == res.limits["memory"]        # no overcommit: OOM-kill, not swap
        if name in GPU_ASSETS:
            assert gpu == "1" and a.op.pool == GPU_POOL
            assert any(t.key == "nvidia.com/gpu" for t in pod.tolerations)
        else:
            assert gpu is None and a.op.pool is None
        seen.add(name)
    assert set(GPU_ASSETS) <= seen


def test_helm_values_select_the_k8s_route_and_share_one_data_volume():
    from pathlib import Path

    import yaml

    deploy = Path(__file__).resolve().parents[2] / "deploy"
    values = yaml.safe_load((deploy / "helm" / "values.yaml").read_text())
    claim = yaml.safe_load((deploy / "helm" / "data-pvc.yaml").read_text())
    (user,) = values["dagster-user-deployments"]["deployments"]
    assert user["dagsterApiGrpcArgs"] == ["-m", "kneenav_pipeline.definitions"]
    assert {"name": "KNEENAV_DEPLOYMENT", "value": "k8s"} in user["env"]
    launcher = values["runLauncher"]
    assert launcher["type"] == "K8sRunLauncher"
    assert "KNEENAV_DEPLOYMENT=k8s" in launcher["config"]["k8sRunLauncher"]["envVars"]
    claims = {v["persistentVolumeClaim"]["claimName"] for v in
              user["volumes"] + launcher["config"]["k8sRunLauncher"]["volumes"]}
    assert claims == {claim["metadata"]["name"]} and "ReadWriteMany" in claim["spec"]["accessModes"]



FORKED_STEP = """
import multiprocessing, os, sys

def threads(queue):
    import cv2, torch
    queue.put((torch.get_num_threads(), cv2.getNumThreads(), os.environ.get("OMP_NUM_THREADS")))

if __name__ == "__main__":
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["kneenav_pipeline.defs.step_threads", "torch", "cv2"])
    queue = ctx.Queue()
    child = ctx.Process(target=threads, args=(queue,))
    child.start()
    print(*queue.get(timeout=120))
    child.join()
    import torch
    print(torch.get_num_threads())
"""


def test_steps_forked_from_the_forkserver_get_the_thread_budget(monkeypatch, tmp_path):
    """Each step process of the local executor runs cores // concurrent steps threads (>= 1), set in
    the forkserver before the libraries load; the process that starts the forkserver, and any
    other that imports the module, keeps its own."""
    import os

    from kneenav_pipeline.defs import step_threads
    from kneenav_pipeline.lib.errors import KneeNavError

    monkeypatch.delenv("KNEENAV_STEP_THREADS", raising=False)
    monkeypatch.delenv("DAGSTER_MULTIPROCESS_EXECUTOR_MAX_CONCURRENT", raising=False)
    assert step_threads.step_threads(cpu_count=2) == 1 and step_threads.step_threads(cpu_count=16) == 1
    assert step_threads.step_threads(cpu_count=16, max_concurrent=4) == 4
    assert step_threads.step_threads(cpu_count=2, max_concurrent=8) == 1
    monkeypatch.setenv("KNEENAV_STEP_THREADS", "3")
    assert step_threads.step_threads(cpu_count=2) == 3
    monkeypatch.setenv("KNEENAV_STEP_THREADS", "two")
    with pytest.raises(KneeNavError, match="KNEENAV_STEP_THREADS"):
        step_threads.step_threads()
    assert not step_threads.in_forkserver()
    # a real forkserver, in a process of its own (this one's forkserver, if any, is left alone)
    script = tmp_path / "forked_step.py"
    script.write_text(FORKED_STEP)
    cores = os.cpu_count() or 1
    parents = set()
    for env, budget in (({}, 1), ({"DAGSTER_MULTIPROCESS_EXECUTOR_MAX_CONCURRENT": "1"}, cores),
                        ({"KNEENAV_STEP_THREADS": "0"}, None)):
        run_env = {k: v for k, v in os.environ.items()
                   if k not in ("KNEENAV_STEP_THREADS", "OMP_NUM_THREADS", "DAGSTER_MULTIPROCESS_EXECUTOR_MAX_CONCURRENT")}
        out = subprocess.run([sys.executable, str(script)], env={**run_env, **env}, capture_output=True, text=True,
                             timeout=300, check=True).stdout.split()
        torch_threads, cv2_threads, omp, parent_threads = out
        if budget is None:                     # 0: the libraries' own defaults
            assert omp == "None" and int(torch_threads) == int(parent_threads)
        else:
            assert (int(torch_threads), int(cv2_threads), omp) == (budget, budget, str(budget))
        parents.add(parent_threads)
    assert len(parents) == 1 and int(parents.pop()) >= 1           # the parent keeps its default, every time


SHARED_STEPS = """
import multiprocessing, os

def step(queue, together, done):
    import torch
    from kneenav_pipeline.lib.frame_pool import sync_library_threads
    together.wait()                          # both steps running
    queue.put(("together", sync_library_threads(), torch.get_num_threads()))
    done.wait()

def alone(queue):
    import gc, cv2, torch
    from kneenav_pipeline.lib.frame_pool import sync_library_threads
    queue.put(("alone", sync_library_threads(), torch.get_num_threads(), cv2.getNumThreads(),
               os.environ.get("KNEENAV_STEP_REGISTRY", "none"), gc.get_freeze_count() > 100000))

if __name__ == "__main__":
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["kneenav_pipeline.defs.step_threads", "torch", "cv2"])
    queue, together, done = ctx.Queue(), ctx.Barrier(2), ctx.Event()
    steps = [ctx.Process(target=step, args=(queue, together, done)) for _ in range(2)]
    for p in steps:
        p.start()
    print(*queue.get(timeout=120), *queue.get(timeout=120))
    done.set()
    for p in steps:
        p.join()
    last = ctx.Process(target=alone, args=(queue,))
    last.start()
    print(*queue.get(timeout=120))
    last.join()
"""


def test_the_step_budget_follows_the_steps_running_beside(tmp_path):
    """Under the forkserver each step process is entered in the step registry as it forks: two
    steps running together share the cores, a step running alone gets them all (torch and OpenCV
    sized to it when the step's frame pool or training asks); the registry goes with the
    forkserver; a fixed $KNEENAV_STEP_THREADS keeps no registry. Either way a step starts with
    the preloaded modules' objects frozen out of the garbage collector's walks."""
    import os
    import time

    script = tmp_path / "shared_steps.py"
    script.write_text(SHARED_STEPS)
    cores = os.cpu_count() or 1
    run_env = {k: v for k, v in os.environ.items() if k not in
               ("KNEENAV_STEP_THREADS", "OMP_NUM_THREADS", "DAGSTER_MULTIPROCESS_EXECUTOR_MAX_CONCURRENT",
                "KNEENAV_STEP_REGISTRY")}

    def steps(env):
        return subprocess.run([sys.executable, str(script)], env={**run_env, **env}, capture_output=True, text=True,
                              timeout=300, check=True).stdout.splitlines()

    out = steps({})
    shared = max(1, cores // 2)
    assert out[0].split() == ["together", str(shared), str(shared), "together", str(shared), str(shared)]
    word, budget, torch_threads, cv2_threads, registry, frozen = out[1].split()
    assert (word, int(budget), int(torch_threads), int(cv2_threads), frozen) == ("alone", cores, cores, cores, "True")
    for _ in range(100):                   # the forkserver exits once it sees its parent gone
        if not os.path.exists(registry):
            break
        time.sleep(0.1)
    assert registry != "none" and not os.path.exists(registry)
    fixed = steps({"KNEENAV_STEP_THREADS": "1"})
    assert fixed[0].split() == ["together", "1", "1", "together", "1", "1"]
    assert fixed[1].split() == ["alone", "1", "1", "1", "none", "True"]
