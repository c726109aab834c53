"""The BEV encoder interface ``F_enc`` and the registry that makes encoders pluggable.

An encoder lifts surround-camera images to ego-aligned BEV features ``o`` (``B×C×H×W``) on the
prior grid of a :class:`contract.geometry.BevSpec` (rows = ego y ascending, columns = ego x
ascending, 0.3 m cells by default).  Every lifting strategy (geometric/IPM sampling here, an
LSS-style depth encoder in ``lss.py``) implements :class:`BevEncoder` in its own module and registers
itself under a name, so :class:`model.nmp.NMPConfig` can select it with a string::

    @register_encoder("lss")
    class LssEncoder(BevEncoder):
        def __init__(self, *, bev: BevSpec, out_channels: int, depth_bins: int = 48) -> None: ...
        def forward(self, images, intrinsics, sensor2ego, *, image_size=None) -> Tensor: ...
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, TypeVar

from torch import Tensor, nn

from nmp.contract.geometry import BevSpec
from nmp.model.encoders.camera import ImageSize
from nmp.model.layers import ConvNormAct, LayerType, init_weights

__all__ = [
    "BevEncoder",
    "available_encoders",
    "bev_head",
    "build_encoder",
    "check_camera_inputs",
    "lift_grid",
    "register_encoder",
]


def lift_grid(bev: BevSpec, lift_scale: int) -> BevSpec:
    """The grid an encoder lifts onto: ``bev`` ``lift_scale``× finer (its head then strides back to ``bev``)."""
    if lift_scale < 1:
        raise ValueError(f"lift_scale must be positive, got {lift_scale}")
    return bev.scaled(lift_scale)


def bev_head(
    in_channels: int,
    out_channels: int,
    *,
    lift_scale: int = 1,
    norm_layer: LayerType = nn.BatchNorm2d,
    act_layer: LayerType = nn.ReLU,
) -> nn.Sequential:
    """Lifted features on the :func:`lift_grid` → ``C`` channels on the BEV grid: two convs and a 1×1.

    The first conv strides by ``lift_scale``, summarising each output cell's ``lift_scale²`` lifted cells.
    """
    layers = {"norm_layer": norm_layer, "act_layer": act_layer}
    head = nn.Sequential(
        ConvNormAct(in_channels, out_channels, kernel_size=max(3, 2 * lift_scale - 1), stride=lift_scale, **layers),
        ConvNormAct(out_channels, out_channels, **layers),
        nn.Conv2d(out_channels, out_channels, 1),
    )
    head.apply(init_weights)
    return head


class BevEncoder(nn.Module, ABC):
    """Base class of BEV encoders: images + calibration → BEV features at the prior resolution.

    Attributes:
        bev: the BEV grid the output lives on; ``H, W = bev.shape``.
        out_channels: ``C``, channels of the output (= the prior's channels).
    """

    def __init__(self, *, bev: BevSpec, out_channels: int) -> None:
        super().__init__()
        if out_channels < 1:
            raise ValueError(f"out_channels must be positive, got {out_channels}")
        self.bev = bev
        self.out_channels = out_channels

    @abstractmethod
    def forward(
        self,
        images: Tensor,
        intrinsics: Tensor,
        sensor2ego: Tensor,
        *,
        image_size: ImageSize | None = None,
    ) -> Tensor:
        """Lift camera images to BEV features.

        Args:
            images: ``B×N×3×h×w`` float RGB in ``[0, 1]`` (``N`` cameras, possibly resized).
            intrinsics: ``B×N×3×3`` pinhole intrinsics in pixels of the original image.
            sensor2ego: ``B×N×4×4`` camera-to-ego transforms (camera x right, y down, z forward; metres).
            image_size: original ``(width, height)`` the intrinsics refer to (shared, or ``B×N×2``);
                ``None`` = the size of ``images``.

        Returns:
            ``B×C×H×W`` BEV features, ``C = out_channels``, ``(H, W) = bev.shape``.
        """


def check_camera_inputs(images: Tensor, intrinsics: Tensor, sensor2ego: Tensor) -> None:
    """Raise ``ValueError`` naming the argument whose shape does not fit ``B×N×…``."""
    if images.ndim != 5 or images.shape[2] != 3:
        raise ValueError(f"images must be B×N×3×h×w, got shape {tuple(images.shape)}")
    b, n = images.shape[:2]
    if tuple(intrinsics.shape) != (b, n, 3, 3):
        raise ValueError(f"intrinsics must be {(b, n, 3, 3)} to match images, got {tuple(intrinsics.shape)}")
    if tuple(sensor2ego.shape) != (b, n, 4, 4):
        raise ValueError(f"sensor2ego must be {(b, n, 4, 4)} to match images, got {tuple(sensor2ego.shape)}")


_REGISTRY: dict[str, type[BevEncoder]] = {}
E = TypeVar("E", bound=type[BevEncoder])


def register_encoder(name: str) -> Callable[[E], E]:
    """Class decorator: make an encoder buildable as ``build_encoder(name, ...)``."""

    def add(cls: E) -> E:
        if name in _REGISTRY and _REGISTRY[name] is not cls:
            raise ValueError(f"encoder {name!r} is already registered by {_REGISTRY[name].__qualname__}")
        _REGISTRY[name] = cls
        return cls

    return add


def available_encoders() -> list[str]:
    """Names accepted by :func:`build_encoder`."""
    return sorted(_REGISTRY)


def build_encoder(name: str, *, bev: BevSpec, out_channels: int, **kwargs: Any) -> BevEncoder:
    """Build the registered encoder ``name``; ``kwargs`` go to its keyword-only constructor."""
    try:
        cls = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown encoder {name!r}; available: {available_encoders()}") from None
    return cls(bev=bev, out_channels=out_channels, **kwargs)
