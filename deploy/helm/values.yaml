# KneeNav on Kubernetes with the official Dagster Helm chart (https://dagster.io/helm, chart
# "dagster/dagster" of the same release as the pinned dagster, 1.13.27):
#
#   helm repo add dagster https://dagster-io.github.io/helm
#   helm upgrade --install kneenav dagster/dagster --version 1.13.27 -f deploy/helm/values.yaml
#   kubectl exec deploy/kneenav-daemon -- dagster instance concurrency set gpu 2   # GPUs to share
#
# Runs are launched as Kubernetes Jobs (K8sRunLauncher); inside a run, KNEENAV_DEPLOYMENT=k8s selects
# the k8s_job_executor, so every step is its own pod with the resources of its asset's
# dagster-k8s/config tag (kneenav_pipeline/defs/deployment.py): 1 nvidia.com/gpu for training and
# inference steps, which also share the "gpu" concurrency pool.
#
# The data root is a ReadWriteMany volume mounted at /data in every pod (frames, masks, clouds and
# models are files read with OpenCV/Open3D/torch, which need a POSIX path). Create the claim first
# (deploy/helm/data-pvc.yaml). Image: deploy/Dockerfile.

global:
  serviceAccountName: kneenav

dagster-user-deployments:
  enabled: true
  deployments:
    - name: kneenav
      image:
        repository: registry.example.org/kneenav     # your registry: docker build -f deploy/Dockerfile .
        tag: "0.1.0"
        pullPolicy: IfNotPresent
      dagsterApiGrpcArgs: ["-m", "kneenav_pipeline.definitions"]
      port: 3030
      env:
        - name: KNEENAV_DEPLOYMENT
          value: k8s
        - name: KNEENAV_DATA
          value: /data
        - name: KNEENAV_REPROCESS_CRON
          value: "0 2 * * *"
      volumes:
        - name: kneenav-data
          persistentVolumeClaim:
            claimName: kneenav-data
      volumeMounts:
        - name: kneenav-data
          mountPath: /data
      resources:
        requests: {cpu: 500m, memory: 2Gi}
        limits: {memory: 2Gi}

runLauncher:
  type: K8sRunLauncher
  config:
    k8sRunLauncher:
      # the run pod only orchestrates (k8s_job_executor): small
      envVars:
        - "KNEENAV_DEPLOYMENT=k8s"
        - "KNEENAV_DATA=/data"
      volumes:
        - name: kneenav-data
          persistentVolumeClaim:
            claimName: kneenav-data
      volumeMounts:
        - name: kneenav-data
          mountPath: /data
      runK8sConfig:
        containerConfig:
          resources:
            requests: {cpu: 250m, memory: 1Gi}
            limits: {memory: 1Gi}

dagsterDaemon:
  enabled: true
  runCoordinator:
    enabled: true
    type: QueuedRunCoordinator
    config:
      queuedRunCoordinator:
        maxConcurrentRuns: 8          # sessions in flight; GPU steps are limited by the "gpu" pool

postgresql:
  enabled: true                       # run, event and schedule storage (the local setup uses sqlite)
