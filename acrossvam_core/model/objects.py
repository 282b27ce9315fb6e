"""Object particles: the scene's objects as extra dynamics slots beside the K robot parts.

An instruction such as "push the red cube" names an object; the robot particles alone do not say
where it is. Each object of a clip becomes a slot with the particle geometry ``[p, s, d, q]`` of its
label mask (the same :func:`~acrossvam_core.model.geometry.mask_geometry` as the parts) and a fixed
appearance descriptor that lets the text pick it out among distractors of the same colour or shape:

- mean RGB over the object's pixels in the context frames (3), and the chroma ``rgb / Σrgb`` (3);
- shape cues of the mask in the last context frame: fill ratio of its bounding box, bounding-box
  aspect ``h / (w + h)``, and the luminance spread inside the mask (shading differs between a flat
  cube face, a sphere and a cylinder) (3);
- shading and outline cues there (8): the fractions of the mask's pixels darker than 0.85 and
  brighter than 1.15 times its mean luminance (a cube's faces are lit in steps, a sphere in a
  gradient), the minor/major axis ratio of the mask's second moments, the top-half minus bottom-half
  luminance, the mean and the high fraction of the luminance gradient (edges between faces), the
  depth spread inside the mask (a sphere curves away, a face is flat; 0 without depth), and the area
  over the enclosing circle's;
- ``valid``: the object is visible in at least one context frame (1).

Colour alone cannot tell a red cube from a red sphere: with the first nine cues a bilinear
text-appearance score found the named object in 65% of the validation clips of SimVRS v2, with the
shading and outline cues in 96% (25 of 26).

Appearance uses the context frames only, and the context rows of the geometry are recomputed from
the context masks alone, so nothing leaks from the future. Slots beyond a clip's objects are padding
(``valid`` 0, masked out of attention). Object order carries no meaning: every object slot shares one
learned embedding, so the dynamics is permutation-equivariant over objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from acrossvam_core.model.geometry import context_geometry, mask_geometry

MAX_OBJECTS = 4
APPEARANCE_DIM = 18
VALID = APPEARANCE_DIM - 1  # the last appearance column
NO_REFERENT = MAX_OBJECTS  # the referring target of a text that names no object
UNKNOWN_REFERENT = -1  # no structured task: what the text names is not known


def named_object(task: dict | None, objects: list[dict]) -> int:
    """The slot of the object a clip's structured ``task`` names (``task["object"]`` among the
    names of ``objects`` = ``provenance.objects``, slot i = object i); :data:`NO_REFERENT` when the
    task names none; :data:`UNKNOWN_REFERENT` without a task or when the name is not a slot's."""
    if not task:
        return UNKNOWN_REFERENT
    name = task.get("object")
    if name is None:
        return NO_REFERENT
    names = [o.get("name") for o in objects[:MAX_OBJECTS]]
    return names.index(name) if name in names else UNKNOWN_REFERENT


@dataclass(frozen=True, eq=False)
class ObjectInputs:
    """Object slots of a batch.

    geometry: ``(B, T, N, 6)`` float = ``[px, py, sx, sy, d, q]`` per object and step (T may be the
    context only); appearance: ``(B, N, APPEARANCE_DIM)`` float, its last column ``valid`` in {0, 1}.
    """

    geometry: torch.Tensor
    appearance: torch.Tensor

    def __post_init__(self) -> None:
        g, a = self.geometry, self.appearance
        if g.ndim != 4 or g.shape[-1] != 6:
            raise ValueError(f"ObjectInputs.geometry must be (B, T, N, 6), got {tuple(g.shape)}")
        if a.shape != (g.shape[0], g.shape[2], APPEARANCE_DIM):
            raise ValueError(
                f"ObjectInputs.appearance must be (B, N, {APPEARANCE_DIM}) = "
                f"({g.shape[0]}, {g.shape[2]}, {APPEARANCE_DIM}), got {tuple(a.shape)}"
            )

    @property
    def valid(self) -> torch.Tensor:
        """``(B, N)`` bool: the slot holds an object seen in the context."""
        return self.appearance[..., VALID] > 0.5

    @classmethod
    def from_numpy(cls, geometry: np.ndarray, appearance: np.ndarray) -> ObjectInputs:
        return cls(
            torch.from_numpy(np.asarray(geometry, np.float32)),
            torch.from_numpy(np.asarray(appearance, np.float32)),
        )

    @classmethod
    def empty(cls, batch: int, steps: int, slots: int = MAX_OBJECTS) -> ObjectInputs:
        """No objects (every slot padding)."""
        return cls(torch.zeros(batch, steps, slots, 6), torch.zeros(batch, slots, APPEARANCE_DIM))

    def to(self, device: torch.device | str) -> ObjectInputs:
        """Both fields on ``device``."""
        return ObjectInputs(self.geometry.to(device), self.appearance.to(device))

    def index_time(self, index: slice) -> ObjectInputs:
        return ObjectInputs(self.geometry[:, index], self.appearance)

    def index_batch(self, index: slice | torch.Tensor | np.ndarray | list[int]) -> ObjectInputs:
        return ObjectInputs(self.geometry[index], self.appearance[index])

    def permute_slots(self, order: torch.Tensor | list[int]) -> ObjectInputs:
        """The same objects in another slot order (``order`` (N,) indices)."""
        return ObjectInputs(self.geometry[:, :, order], self.appearance[:, order])


def object_masks_onehot(labels: np.ndarray, slots: int = MAX_OBJECTS) -> np.ndarray:
    """uint8 label maps (T, H, W) (0 none, i + 1 object i) → bool (T, slots, H, W)."""
    ids = np.arange(1, slots + 1, dtype=labels.dtype)
    return labels[:, None] == ids[None, :, None, None]


def clip_objects(
    frames: np.ndarray,
    labels: np.ndarray,
    depth: np.ndarray | None,
    context: int,
    slots: int = MAX_OBJECTS,
) -> tuple[np.ndarray, np.ndarray]:
    """One clip's object slots: frames uint8 (T, H, W, 3), labels uint8 (T, H, W), depth (T, H, W) or
    None → geometry float32 (T, slots, 6) (context rows from the context masks alone) and appearance
    float32 (slots, APPEARANCE_DIM). Objects with an id above ``slots`` are dropped."""
    masks = object_masks_onehot(labels, slots)
    geometry = mask_geometry(masks, depth)
    geometry[:context] = context_geometry(masks, depth, context)
    ctx_depth = None if depth is None else depth[:context]
    return geometry, object_appearance(frames[:context], masks[:context], ctx_depth)


def object_appearance(frames: np.ndarray, masks: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
    """Context frames uint8 (C, H, W, 3), object masks bool (C, N, H, W) and depth (C, H, W) or None
    → (N, APPEARANCE_DIM)."""
    n = masks.shape[1]
    out = np.zeros((n, APPEARANCE_DIM), np.float32)
    rgb = frames.astype(np.float32) / 255.0
    for i in range(n):
        m = masks[:, i]
        if not m.any():
            continue
        px = rgb[m]  # (P, 3) over every context frame
        mean = px.mean(axis=0)
        t = int(np.flatnonzero(m.any(axis=(1, 2)))[-1])  # the last context frame that shows it
        last = m[t]
        ys, xs = np.nonzero(last)
        h, w = ys.max() - ys.min() + 1, xs.max() - xs.min() + 1
        lum = rgb[t][last].mean(axis=1)
        out[i, :3] = mean
        out[i, 3:6] = mean / max(float(mean.sum()), 1e-3)
        out[i, 6] = last.sum() / float(h * w)
        out[i, 7] = h / float(h + w)
        out[i, 8] = lum.std() * 4.0  # ~0.05–0.2 → unit scale
        out[i, 9:17] = _shading_outline(rgb[t].mean(axis=-1), last, None if depth is None else depth[t])
        out[i, VALID] = 1.0
    return out


def _shading_outline(lum: np.ndarray, mask: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
    """The 8 shading and outline cues of one mask (H, W) on a luminance image (H, W) in [0, 1],
    each scaled to about unit range (module docstring)."""
    inside = lum[mask]
    rel = inside / max(float(inside.mean()), 1e-3)
    ys, xs = np.nonzero(mask)
    yc, xc = ys.mean(), xs.mean()
    cov = np.cov(np.stack([ys, xs]).astype(np.float64)) if len(ys) > 2 else np.eye(2)
    minor, major = np.linalg.eigvalsh(cov + 1e-6 * np.eye(2))
    upper = ys < yc
    top = float(inside[upper].mean()) if upper.any() else float(inside.mean())
    bottom = float(inside[~upper].mean()) if (~upper).any() else float(inside.mean())
    gy, gx = np.gradient(lum)
    grad = np.hypot(gy, gx)[mask]
    spread = float(depth[mask].std()) if depth is not None else 0.0
    radius = float(np.hypot(ys - yc, xs - xc).max()) + 0.5
    return np.array(
        [
            (rel < 0.85).mean(),
            (rel > 1.15).mean(),
            minor / major,
            (top - bottom) * 4.0,
            grad.mean() * 10.0,
            (grad > 0.05).mean(),
            spread * 100.0,
            mask.sum() / (np.pi * radius**2),
        ],
        np.float32,
    )
