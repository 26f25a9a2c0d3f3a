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
