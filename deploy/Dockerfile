# The user-code image for deploy/helm/values.yaml: the pipeline with its pinned dependencies.
# GPU nodes: the CUDA runtime comes with the torch wheel; the node needs the NVIDIA device plugin.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libgomp1 ffmpeg \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/kneenav
COPY pyproject.toml README.md workspace.yaml ./
COPY kneenav_pipeline ./kneenav_pipeline
COPY assets_config ./assets_config
# editable: the parameters in assets_config/ are read from beside the package
RUN pip install --no-cache-dir -e .
ENV DAGSTER_HOME=/opt/dagster/dagster_home KNEENAV_DEPLOYMENT=k8s KNEENAV_DATA=/data
RUN mkdir -p $DAGSTER_HOME
