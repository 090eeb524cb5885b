"""The cameras' response: from scene radiance (linear RGB) to the 8-bit image a camera writes.

Like the six nuScenes cameras, each camera meters its own frame (auto exposure on
the log-average luminance, not fully compensating, so a frame facing bright sky or
a sunlit wall comes out with a different exposure than its neighbour), and each
has its own exposure bias, white balance and lens vignetting; then a filmic tone
curve, display gamma and a little sensor noise. Everything is a deterministic
function of the frame (the metering is a float64 NumPy reduction, whatever the
number of torch threads; the noise is a hash of the pixel and the frame), so the
images stay byte-identical per seed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rubik_dataset.conventions import CAMERA_CHANNELS
from rubik_dataset.world.noise import hash_cell

KEY_TARGET = 0.16   # log-average linear luminance the metering aims at
GAMMA = 2.2


@dataclass(frozen=True)
class Response:
    ev: float = 0.0                           # exposure bias (stops)
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # linear RGB gains
    vignette: float = 0.0                     # relative fall-off at the image corners
    auto_exposure: float = 0.85               # fraction of the metered correction applied
    noise_dn: float = 0.0                     # sensor noise (8-bit steps, at mid grey)
    noise_seed: int = 0


NEUTRAL = Response()


def camera_response(world_seed: int, channel: str, timestamp_us: int, noise_dn: float = 1.2) -> Response:
    """The response of `channel` in the scene of `world_seed`, for its frame at `timestamp_us`:
    the bias, white balance and vignetting are fixed per camera and scene, the noise per frame."""
    rng = np.random.default_rng(np.random.SeedSequence([world_seed, CAMERA_CHANNELS.index(channel), 0x657870]))
    ev = float(rng.uniform(-0.45, 0.45))
    temp = float(rng.uniform(-1.0, 1.0))   # warm / cool cast
    tint = float(rng.uniform(-0.4, 0.4))   # green / magenta
    wb = (1.0 + 0.08 * temp, 1.0 + 0.03 * tint, 1.0 - 0.08 * temp)
    vignette = float(rng.uniform(0.15, 0.35))
    return Response(ev, wb, vignette, 0.85, noise_dn, int(timestamp_us % (1 << 31)) ^ CAMERA_CHANNELS.index(channel))


def _log_average(lum: np.ndarray) -> float:
    return float(np.exp(np.mean(np.log(lum.astype(np.float64) + 1e-4))))


def tone_curve(x: torch.Tensor) -> torch.Tensor:
    """Filmic curve (the ACES fit of Narkowicz): a soft shoulder instead of clipping highlights."""
    return ((x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14)).clamp(0, 1)


def develop(radiance: torch.Tensor, response: Response, K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H*W, 3) linear radiance, row-major -> (H, W, 3) uint8."""
    dev = radiance.device
    wb = torch.tensor(response.white_balance, dtype=torch.float32, device=dev)
    x = radiance.float() * wb
    lum = (x @ torch.tensor([0.2126, 0.7152, 0.0722], device=dev)).cpu().numpy()
    key = _log_average(lum[::7])  # a fixed subsample: same pixels every time
    gain = (KEY_TARGET / key) ** response.auto_exposure * 2.0 ** response.ev
    x = x * float(gain)
    if response.vignette:
        v, u = torch.meshgrid(torch.arange(height, device=dev, dtype=torch.float32),
                              torch.arange(width, device=dev, dtype=torch.float32), indexing="ij")
        r2 = ((u - float(K[0, 2])) ** 2 + (v - float(K[1, 2])) ** 2) / (0.25 * (width ** 2 + height ** 2))
        x = x * (1 - response.vignette * r2.reshape(-1, 1))
    y = tone_curve(x) ** (1 / GAMMA)
    if response.noise_dn:
        idx = torch.arange(height * width, device=dev, dtype=torch.int64)
        iu, iv = idx % width, idx // width
        # ~N(0, 1) from three uniforms per channel; a little more noise in the shadows (read noise)
        n = torch.stack([sum(hash_cell(iu, iv, response.noise_seed, 3 * c + k) for k in range(3)) - 1.5
                         for c in range(3)], -1) * 2.0
        y = y + n * (response.noise_dn / 255.0) * (1.3 - 0.6 * y)
    return (y.clamp(0, 1) * 255 + 0.5).to(torch.uint8).reshape(height, width, 3).cpu().numpy()


def to_linear(albedo: torch.Tensor) -> torch.Tensor:
    """Display-referred colours (how the materials are written) -> linear reflectance."""
    return albedo.clamp(0, 1) ** GAMMA


def exposure_times(timestamp_us: int, exposure_ms: float, samples: int) -> list[int]:
    """Sub-frame times for motion blur: `samples` instants spread over the exposure, centred
    on the timestamp (the frame's truth is at the timestamp itself)."""
    if samples <= 1 or exposure_ms <= 0:
        return [int(timestamp_us)]
    half = exposure_ms * 500.0
    return [int(round(timestamp_us - half + 2 * half * k / (samples - 1))) for k in range(samples)]

