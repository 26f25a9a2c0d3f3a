"""Resources: the data layout, stage parameters, compute device and the FFmpeg binary."""

from __future__ import annotations

from dagster import ConfigurableResource

from ..config import PACKAGE_CONFIG_DIR, stage_params
from ..lib.layout import DataLayout


class DataLayoutResource(ConfigurableResource):
    """The data root (``--data``, ``$KNEENAV_DATA``, default ``./data``) and its layout."""

    root: str

    def layout(self) -> DataLayout:
        return DataLayout(self.root)


class ParamsResource(ConfigurableResource):
    """Typed stage parameters from ``assets_config/<stage>.yaml`` plus an optional preset."""

    config_dir: str = str(PACKAGE_CONFIG_DIR)
    preset: str = ""

    def stage(self, name: str):
        return stage_params(name, self.preset or None, self.config_dir)


class ComputeDeviceResource(ConfigurableResource):
    """Where torch work runs: ``auto`` picks cuda when available, else cpu."""

    device: str = "auto"

    def torch_device(self) -> str:
        if self.device != "auto":
            return self.device
        import torch  # heavy: only inside the asset bodies that train or infer

        return "cuda" if torch.cuda.is_available() else "cpu"


class FFmpegResource(ConfigurableResource):
    """The FFmpeg binary: imageio-ffmpeg's static build unless a path is given."""

    binary: str = ""

    def exe(self) -> str:
        from ..lib.frames import ffmpeg_executable

        return ffmpeg_executable(self.binary or None)
