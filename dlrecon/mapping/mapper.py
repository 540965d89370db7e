"""The incremental mapper: for each keyframe, grow, optimise a covisible window, feed the map's
probability back to the pixels and the Gaussians, and prune confirmed dynamic objects; then a final
pass over all keyframes.

Per keyframe k (poses stay as tracked):
1. render the map at k; seed Gaussians where it is empty or behind the observation (`seeding`);
2. optimise k and its most covisible earlier keyframes with the DL-SLAM loss until the relative
   variance of the recent window losses drops below tau_var (or the iteration cap); the pixels of
   objects in the global dynamic set weigh 0 in every keyframe (P = 1 there, as in P_post); so do the pixels a view sees
   through the map's opaque surface (`transient`: a mover whose depth lies behind the wall);
3. feedback: P^_k rendered, P' = P^_k ** gamma, P_post = Bayes(P', P_k); visible Gaussians whose
   centres are not occluded and land on their own label take p_i = P_post at their pixel; in the
   written P_post, pixels of objects already in the global dynamic set are 1 (the map removed them
   as dynamic, so it renders nothing dynamic there);
4. object level: p_o from recency weights; confirmed objects lose all their Gaussians and seed no more.
   "Confirmed object" in a view means its id there covers at most map.confirmed_area_factor x its area over
   the confirming streak (ours, issue 23): a segmenter that later gives the id to a larger region (the floor
   a moved box stood on) names something new, which is weighted, seeded and fed back like any other pixel;
   but for its pixels whose colour matches the object's at confirmation (map.confirmed_colour_dist, ours: the
   box at rest inside that region), when those are no larger than the object was (`object_level.owned_mask`);
   with map.confirmed_colour_everywhere (ours) every confirmed object owns only its pixels of its colour;
   with map.confirmed_colour_tie (ours) those pixels count only in the pieces that touch the object's last owned
   pixels, grown by its motion (a broad colour model matches far-off surfaces too).
The loop's order can be the paper's (issue 23; each off by default, measured in docs/BENCH_ABLATION.md):
`map.feedback_after_pruning` runs 4 before 3, so P^_k comes from the map purified at k;
`map.loss_uses_post` weighs a keyframe by 1 - P_post in the windows after its feedback (else 1 - P_k);
`map.refine_in_loop` runs the label refinement (semantics.refine.LoopRefiner) between 2 and 3, so its merges
relabel the Gaussians and keyframes before k's object probabilities.

Then the static map is cleaned (`cleanup`): Gaussians whose p_i stays above static_max_prob, those
fewer than min_views keyframes see, and those static views see through (free space) leave it; the keyframes seed again where that left the map empty
(pixels with P_k above static_max_prob excepted); a final pass over all keyframes; with `map.fine_scale`, a fine
pass at that resolution (coarse to fine: the windows and the final pass at resolution_scale, then fine_iters at the
finer keyframes, densifying); the clean-up again, and the Gaussians fainter than static_min_opacity go.
`map.exposure`: every rendered colour is mapped by its keyframe's affine (gain and offset per channel, optimised
with the map, keyframe 0 fixed), so the map's colours are keyframe 0's exposure.
What leaves the static map as dynamic (confirmed objects and high-p_i Gaussians) is kept in
`MapResult.dynamic` (map/gaussians_dynamic.npz). Colours are projected onto [0, 1] after every step.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import cv2
import numpy as np
import torch
from torch import Tensor

from dlrecon.config import MapConfig
from dlrecon.gaussians import rasterize
from dlrecon.gaussians.densify import DensifyRule, GradientStats, densify_and_prune
from dlrecon.gaussians.losses import iso_loss, mapping_loss
from dlrecon.gaussians.model import ATTRS, PARAMS, GaussianMap
from dlrecon.probability.object_level import (
    DynamicObjectSet,
    bayes_fuse,
    colour_model,
    consistent_ids,
    label_areas,
    object_probabilities,
    owned_mask,
    power_scale,
    whole_ids,
)

from .cleanup import floaters, free_space, hidden
from .keyframes import Keyframe, MapInputs, camera_for
from .seeding import covisibility, sample_points, seed_gaussians, seed_mask
from .transient import see_through

log = logging.getLogger("dlrecon")

COVIS_POINTS = 300  # depth samples per keyframe for the covisibility test
OCCLUSION_SLACK = 1.1  # a Gaussian centre within 10% of the rendered surface depth counts as seen
REMOVED_GROW_PX = 1  # mapping pixels around a removed object that the loss ignores too


@dataclass
class Removal:
    id: int
    cls: str
    confirmed_keyframe: int  # keyframe ordinal
    confirmed_frame: int
    gaussians_removed: int
    area_share: float | None = None  # largest share of a keyframe's pixels over the confirming streak
    colour_lab: tuple | None = None  # ([3] mean, [9] covariance) of its Lab colour over that streak (`colour_model`)


@dataclass
class MapResult:
    gmap: GaussianMap
    prob_post: dict[int, np.ndarray]  # frame -> [H, W] P_post
    removals: list[Removal]
    losses: list[dict]  # {"keyframe", "iter", "loss"}
    object_probs: list[dict]  # {"keyframe", "p": {id: p_o}}
    seconds_per_keyframe: list[float]
    final_seconds: float
    stats: dict = field(default_factory=dict)
    dynamic: list[dict[str, np.ndarray]] = field(default_factory=list)  # Gaussians taken out as dynamic (npz layout)
    mapper: "Mapper | None" = None  # the mapper that made it (renders the final map)


class Mapper:
    def __init__(self, inputs: MapInputs, cfg: MapConfig, seed: int = 0, refiner=None, fine: MapInputs | None = None):
        self.inputs = inputs
        self.fine = fine  # the same keyframes at map.fine_scale, for the fine pass (None: no fine pass)
        self.cfg = cfg
        self.intr = inputs.map_intrinsics
        depths = torch.cat([kf.depth[kf.depth > 0] for kf in inputs.keyframes[:1]])
        self.scene_scale = float(depths.median()) if depths.numel() else 1.0
        s = self.scene_scale
        self.gmap = GaussianMap({
            "means": cfg.lr_means * s, "log_scales": cfg.lr_log_scales, "quats": cfg.lr_quats,
            "opacity_logits": cfg.lr_opacity, "colors": cfg.lr_colors,
        })
        self.rule = DensifyRule(grad_threshold=cfg.densify_grad, dense_extent=0.01 * s, min_opacity=cfg.min_opacity,
                                max_scale=0.2 * s, max_gaussians=cfg.max_gaussians)
        self.dynamic = DynamicObjectSet(cfg.tau_prune, cfg.confirm_keyframes)
        self.generator = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.points = [sample_points(kf, self.intr, COVIS_POINTS) for kf in inputs.keyframes]
        self.post: dict[int, Tensor] = {}  # keyframe ordinal -> [h, w] P_post at the mapping resolution (feedback)
        self.result = MapResult(self.gmap, {}, [], [], [], [], 0.0, mapper=self)
        self.refiner = refiner  # semantics.refine.LoopRefiner: the label refinement inside the loop, or None
        self.exposure: dict[int, Tensor] = {}  # keyframe ordinal -> [2, 3] gain and offset per channel (map.exposure)
        self._exposure_opt: torch.optim.Adam | None = None
        self._areas: dict[int, dict[int, float]] = {}  # keyframe ordinal -> label id -> share of the view
        self._owned: dict[tuple, Tensor] = {}  # (keyframe ordinal, h, w, dynamic set size) -> `owned`

    @classmethod
    def from_map(cls, inputs: MapInputs, cfg: MapConfig, arrays: dict[str, np.ndarray],
                 confirmed: dict[int, int] | None = None, seed: int = 0,
                 areas: dict[int, float] | None = None, colours: dict[int, tuple] | None = None) -> "Mapper":
        """A mapper that continues a saved map (npz layout, `GaussianMap.arrays`) with its global dynamic set
        ({object id: keyframe of confirmation}; areas: {object id: area at confirmation}, see `owned`;
        colours: {object id: colour at confirmation}): the removed objects keep their zero loss weight."""
        m = cls(inputs, cfg, seed)
        m.gmap.add(**{k: torch.from_numpy(np.asarray(arrays[k])) for k in list(PARAMS) + list(ATTRS)})
        m.dynamic.confirmed = dict(confirmed or {})
        m.dynamic.areas = {int(o): float(a) for o, a in (areas or {}).items() if a is not None}
        m.dynamic.colours = {int(o): tuple(c) for o, c in (colours or {}).items() if c is not None}
        return m

    # ----- exposure (map.exposure): an affine colour per keyframe
    def exposed(self, kf: Keyframe, color: Tensor) -> Tensor:
        """The rendered colour as keyframe kf's camera saw it: gain * colour + offset per channel (identity
        without map.exposure and for keyframe 0, the map's reference exposure)."""
        if not self.cfg.exposure or kf.ordinal == 0:
            return color
        if kf.ordinal not in self.exposure:
            self._add_exposure(kf.ordinal, torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]))
        ab = self.exposure[kf.ordinal]
        return color * ab[0] + ab[1]

    def _add_exposure(self, k: int, ab: Tensor) -> None:
        """Keyframe k's affine [2, 3] (gain row, offset row), optimised from now on."""
        ab = ab.float().reshape(2, 3).requires_grad_(True)
        self.exposure[k] = ab
        if self._exposure_opt is None:
            self._exposure_opt = torch.optim.Adam([ab], lr=self.cfg.lr_exposure)
        else:
            self._exposure_opt.add_param_group({"params": [ab]})

    def exposure_table(self) -> dict[str, list[list[float]]]:
        """{keyframe ordinal: [[gain r, g, b], [offset r, g, b]]} of the keyframes with an affine."""
        return {str(k): ab.detach().numpy().round(5).tolist() for k, ab in sorted(self.exposure.items())}

    def set_exposure(self, table: dict) -> None:
        """Continue with saved affines (`exposure_table`), e.g. in the refine stage."""
        for k, ab in (table or {}).items():
            self._add_exposure(int(k), torch.tensor(ab, dtype=torch.float32))

    # ----- rendering
    def render(self, kf: Keyframe, intr=None, extras: bool = False, labels: bool = False, grad: bool = False,
               light: bool = False):
        """The map at kf (`rasterize`; light: colour and depth only, what the optimiser reads)."""
        g = self.gmap.params
        cam = camera_for(kf.c2w, intr or self.intr)
        with torch.set_grad_enabled(grad):
            return rasterize(g["means"], g["log_scales"], g["quats"], g["opacity_logits"], g["colors"], cam,
                             extras=self.gmap.attrs["prob"][:, None] if extras else None,
                             labels=self.gmap.attrs["label"] if labels else None, light=light)

    # ----- steps
    def grow(self, kf: Keyframe, max_prob: float | None = None) -> int:
        alpha = depth = None
        if len(self.gmap):
            out = self.render(kf)
            alpha, depth = out.alpha, out.depth
        mask = seed_mask(kf, alpha, depth, self.cfg.seed_stride, self.cfg.seed_alpha, self.cfg.seed_depth_ratio, set(),
                         max_prob)
        if self.cfg.use_pruning and self.dynamic.confirmed:  # the removed objects' pixels seed nothing
            mask &= ~self.owned(kf)
        new = seed_gaussians(kf, self.intr, mask, self.cfg.seed_stride, self.cfg.init_opacity)
        self.gmap.add(**new)
        return int(mask.sum())

    def window(self, k: int) -> list[Keyframe]:
        """Keyframe k and its window_size - 1 most covisible earlier keyframes."""
        kfs = self.inputs.keyframes
        scores = [(covisibility(self.points[k], kfs[j].c2w, self.intr), j) for j in range(k)]
        scores = sorted((s for s in scores if s[0] > 0), key=lambda t: (-t[0], -t[1]))
        return [kfs[k]] + [kfs[j] for _, j in scores[: self.cfg.window_size - 1]]

    def _weight(self, kf: Keyframe) -> Tensor:
        """[h, w] loss weight 1 - P of a keyframe; 0 on the pixels of objects in the global dynamic set, in
        every keyframe (the map removed them: P = 1 there, as in the written P_post). Otherwise an earlier
        view that saw the object standing still (P low) would paint it back onto the Gaussians behind it."""
        prob = self.post.get(kf.ordinal, kf.weight_prob) if self.cfg.loss_uses_post else kf.weight_prob
        w = (1.0 - prob) if self.cfg.use_pixel_probability else torch.ones_like(kf.prob)
        if self.cfg.use_pruning and self.dynamic.confirmed:
            w = w.masked_fill(self.removed_mask(kf), 0.0)
        return w

    def removed_mask(self, kf: Keyframe) -> Tensor:
        """[h, w] bool: pixels of kf labelled with an object of the global dynamic set, grown by
        REMOVED_GROW_PX (the boundary pixels mix the object's colour in)."""
        m = self.owned(kf).float()[None, None]
        k = 2 * REMOVED_GROW_PX + 1
        return torch.nn.functional.max_pool2d(m, k, 1, REMOVED_GROW_PX)[0, 0] > 0

    def see_through(self, kf: Keyframe, out=None) -> Tensor:
        """[h, w] bool: pixels of kf whose depth lies behind the map's opaque surface and whose colour disagrees
        with it (`transient.see_through`, map.see_through / map.see_through_color). out: the map's full render at
        kf (rendered here when None)."""
        out = self.render(kf) if out is None else out
        return see_through(self.exposed(kf, out.color).detach(), out.depth.detach(), out.alpha.detach(), kf.rgb,
                           kf.depth, self.cfg.see_through, self.cfg.see_through_color)

    def relabel(self, frm: int, to: int) -> None:
        """A label merge for good (refine in the loop): the keyframes' input labels follow the Gaussians'
        (later seeds, p_i updates and loss masks see one object), and frm's confirmation streak ends."""
        for kf in self.inputs.keyframes + (self.fine.keyframes if self.fine is not None else []):
            kf.label.masked_fill_(kf.label == frm, to)
            kf.label_full[kf.label_full == frm] = to
        self.dynamic.streak.pop(frm, None)
        self._areas.clear()
        self._owned.clear()

    def areas(self, kf: Keyframe) -> dict[int, float]:
        """Share of kf's pixels of every label id (`label_areas`), cached per keyframe."""
        if kf.ordinal not in self._areas:
            self._areas[kf.ordinal] = label_areas(kf.label)
        return self._areas[kf.ordinal]

    def owned_ids(self, kf: Keyframe) -> list[int]:
        """The ids of the global dynamic set that own all their pixels in kf: all of them, but for an id whose
        area in kf exceeds map.confirmed_area_factor x its area when confirmed (`object_level.consistent_ids`)."""
        d = self.dynamic
        return consistent_ids(d.confirmed, d.areas, self.areas(kf), self.cfg.confirmed_area_factor) if d.confirmed else []

    def owned(self, kf: Keyframe) -> Tensor:
        """[h, w] bool: kf's pixels that the objects of the global dynamic set own: all of an id's, but for an id
        whose area in kf exceeds map.confirmed_area_factor x its area when confirmed (a region the segmenter
        gave that id later), only those matching its colour then (map.confirmed_colour_dist;
        `object_level.owned_mask`), and with map.confirmed_colour_tie only in the pieces that overlap its last
        owned pixels (`_anchors`; the earlier keyframes' masks are made first, in order)."""
        d = self.dynamic
        if not d.confirmed:
            return torch.zeros_like(kf.label, dtype=torch.bool)
        key = (kf.ordinal, *kf.label.shape, len(d.confirmed))  # the dynamic set only grows; relabel clears it
        if key not in self._owned:
            self._owned = {k: v for k, v in self._owned.items() if k[3] == key[3]}
            anchors = None
            if self.cfg.confirmed_colour_tie > 0 and self.cfg.confirmed_colour_dist > 0:
                for earlier in self.inputs.keyframes[: kf.ordinal]:  # in order: each needs only the ones before it
                    self.owned(earlier)
                anchors = self._anchors(kf)
            self._owned[key] = owned_mask(kf.label, kf.rgb, d.confirmed, d.areas, self.areas(kf),
                                          self.cfg.confirmed_area_factor, d.colours, self.cfg.confirmed_colour_dist,
                                          self.cfg.confirmed_colour_everywhere, anchors)
        return self._owned[key]

    def _anchors(self, kf: Keyframe) -> dict[int, np.ndarray]:
        """{id: [h, w] bool} the spatial tie of `owned` (map.confirmed_colour_tie): each confirmed id's owned
        pixels in the last keyframe before kf where it owned any, dilated by that share of the view's width."""
        h, w = kf.label.shape
        r = max(1, round(self.cfg.confirmed_colour_tie * w))
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        out: dict[int, np.ndarray] = {}
        todo = set(self.dynamic.confirmed)
        for earlier in reversed(self.inputs.keyframes[: kf.ordinal]):
            if not todo or earlier.label.shape != (h, w):
                break
            own, lab = self.owned(earlier).numpy(), earlier.label.numpy()
            for o in [o for o in todo if (own & (lab == o)).any()]:
                out[o] = cv2.dilate((own & (lab == o)).astype(np.uint8), disk) > 0
                todo.discard(o)
        return out

    def owned_full(self, kf: Keyframe) -> np.ndarray:
        """[H, W] bool: `owned` at the working resolution: the pixels of the ids owned in full, and of the grown ids
        where their colour-matched part (found at the mapping resolution) lies."""
        d, cfg = self.dynamic, self.cfg
        keep = whole_ids(d.confirmed, d.areas, self.areas(kf), cfg.confirmed_area_factor, d.colours,
                         cfg.confirmed_colour_dist, cfg.confirmed_colour_everywhere) if d.confirmed else []
        out = np.isin(kf.label_full, keep)
        grown = [o for o in d.confirmed if o not in keep]
        if grown and self.cfg.confirmed_colour_dist > 0:
            part = (self.owned(kf) & ~torch.isin(kf.label, torch.tensor(keep, dtype=torch.int64))).numpy()
            if part.any():
                full_h, full_w = kf.label_full.shape
                up = cv2.resize(part.astype(np.uint8), (full_w, full_h), interpolation=cv2.INTER_NEAREST) > 0
                out |= up & np.isin(kf.label_full, grown)
        return out

    def optimise(self, window: list[Keyframe], max_iters: int, min_iters: int, tag, densify_until: int | None = None,
                 resample: bool = False) -> int:
        """Adam steps on the summed window loss; returns the number of iterations run."""
        cfg = self.cfg
        stats = GradientStats(len(self.gmap))
        recent: list[float] = []
        densify_until = max_iters if densify_until is None else densify_until
        weights = [self._weight(kf) for kf in window]  # the dynamic set does not change within a window
        # what a view sees through the map weighs 0 (transient.py). Without resampling, iteration 1 renders every view
        # of the map as it is now, so its (full) renders give those masks: no separate render per view
        gate = resample and cfg.densify_max_prob < 1.0  # the passes after the clean-up densify off moving pixels
        see_through_pending = cfg.see_through > 0 and len(self.gmap) > 0
        if see_through_pending and resample:
            weights = [w.masked_fill(self.see_through(kf), 0.0) for kf, w in zip(window, weights)]
            see_through_pending = False
        it = 0
        for it in range(1, max_iters + 1):
            if not len(self.gmap):
                break
            views = range(len(window))
            if resample:  # final pass: a random batch of all keyframes
                views = self.rng.choice(len(window), min(cfg.window_size, len(window)), replace=False)
            self.gmap.optimizer.zero_grad(set_to_none=True)
            if self._exposure_opt is not None:
                self._exposure_opt.zero_grad(set_to_none=True)
            total = 0.0
            for v in views:
                kf = window[v]
                out = self.render(kf, grad=True, light=not see_through_pending)
                if see_through_pending:
                    weights[v] = weights[v].masked_fill(self.see_through(kf, out), 0.0)
                loss = mapping_loss(self.exposed(kf, out.color), out.depth, kf.rgb, kf.depth, weights[v],
                                    cfg.lambda_c, cfg.lambda_ssim) / len(views)
                loss.backward()
                blocked = self._on_moving(out.means2d, weights[v]) if gate else None
                stats.add(out.means2d.grad, out.visible, self.intr.width, self.intr.height, blocked)
                total += float(loss.detach())
            see_through_pending = False
            reg = cfg.lambda_reg * iso_loss(self.gmap.params["log_scales"])
            reg.backward()
            total += float(reg.detach())
            self.gmap.optimizer.step()
            if self._exposure_opt is not None:
                self._exposure_opt.step()
            with torch.no_grad():  # a bounded colour space: stored colours stay valid for every export
                self.gmap.params["colors"].clamp_(0.0, 1.0)
            self.result.losses.append({"keyframe": tag, "iter": it, "loss": total})
            recent.append(total)
            if it % cfg.densify_every == 0 and it <= densify_until:
                densify_and_prune(self.gmap, stats, self.rule, self.generator)
            if it >= min_iters and len(recent) >= cfg.var_history:
                r = np.array(recent[-cfg.var_history:])
                if r.var() / max(r.mean() ** 2, 1e-12) < cfg.tau_var:
                    break
        return it

    def _on_moving(self, means2d: Tensor, weight: Tensor) -> Tensor:
        """[N] bool: Gaussians whose centre (means2d [N, 2], pixels) lands on a pixel of the view whose loss weight
        ([h, w], `_weight` and the see-through mask) is below 1 - map.densify_max_prob: P_k above it, a removed
        object's or a see-through pixel. Centres outside the image: False."""
        h, w = weight.shape
        uv = torch.floor(means2d.detach() + 0.5).long()
        u, v = uv[:, 0], uv[:, 1]
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        low = weight[v.clamp(0, h - 1), u.clamp(0, w - 1)] < 1.0 - self.cfg.densify_max_prob
        return inside & low

    def feedback(self, kf: Keyframe) -> np.ndarray:
        """P_post at the working resolution ([H, W]); also updates p_i of the Gaussians seen at kf."""
        cfg = self.cfg
        if len(self.gmap):
            out = self.render(kf, extras=True)
            p_map = power_scale(out.extras[..., 0], cfg.gamma)
        else:
            out, p_map = None, torch.zeros_like(kf.prob)
        post = bayes_fuse(p_map, kf.prob)
        self.post[kf.ordinal] = post
        if out is not None:
            self._update_gaussian_probs(kf, out, post)
        full_h, full_w = kf.prob_full.shape
        p_full = cv2.resize(p_map.numpy().astype(np.float32), (full_w, full_h), interpolation=cv2.INTER_LINEAR)
        post_full = bayes_fuse(p_full, kf.prob_full).astype(np.float32)
        if cfg.use_pruning and self.dynamic.confirmed:
            post_full[self.owned_full(kf)] = 1.0
        return post_full

    def _update_gaussian_probs(self, kf: Keyframe, out, post: Tensor) -> None:
        """p_i <- P_post at the pixel of each visible, unoccluded Gaussian centre whose pixel carries the
        Gaussian's own label (a centre that lands on another object, e.g. behind a removed walker or
        across a boundary, says nothing about its own object)."""
        h, w = post.shape
        means = self.gmap.params["means"].detach()
        w2c = torch.from_numpy(np.linalg.inv(kf.c2w)).float()
        p = means @ w2c[:3, :3].T + w2c[:3, 3]
        z = p[:, 2]
        ok = out.visible & (z > 1e-3)
        zs = torch.where(ok, z, torch.ones_like(z))
        u = torch.floor(self.intr.fx * p[:, 0] / zs + self.intr.cx + 0.5).long()
        v = torch.floor(self.intr.fy * p[:, 1] / zs + self.intr.cy + 0.5).long()
        ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = torch.nonzero(ok).squeeze(1)
        uu, vv = u[idx], v[idx]
        surface = (out.depth / out.alpha.clamp(min=1e-6))[vv, uu]
        front = (z[idx] <= surface * OCCLUSION_SLACK) & (kf.label[vv, uu] == self.gmap.attrs["label"][idx].long())
        idx, uu, vv = idx[front], uu[front], vv[front]
        self.gmap.attrs["prob"][idx] = post[vv, uu].float()

    def prune_objects(self, kf: Keyframe) -> None:
        a = self.gmap.attrs
        p_o = object_probabilities(a["prob"], a["label"], a["created_kf"], kf.ordinal, self.cfg.delta)
        self.result.object_probs.append({"keyframe": kf.ordinal, "frame": kf.frame, "p": {str(o): round(p, 4) for o, p in p_o.items()}})
        if not self.cfg.use_pruning:
            return
        cfg = self.cfg
        counts = cfg.streak_max_dynamic >= 1.0 or float((kf.prob > 0.5).float().mean()) <= cfg.streak_max_dynamic
        confirmed = self.dynamic.update(kf.ordinal, p_o, counts, set(self.areas(kf)) if cfg.streak_needs_view else None)
        streak = self.inputs.keyframes[max(0, kf.ordinal - self.cfg.confirm_keyframes + 1): kf.ordinal + 1]
        for o in confirmed:
            self.dynamic.areas[o] = max(self.areas(s).get(o, 0) for s in streak)
            self.dynamic.colours[o] = colour_model(torch.cat([s.rgb[s.label == o] for s in streak]))
            rows = self.gmap.extract(self.gmap.attrs["label"] == o)
            self.result.dynamic.append(rows)
            removed = len(rows["means"])
            cls = self.inputs.classes.get(o, "unknown")
            self.result.removals.append(Removal(o, cls, kf.ordinal, kf.frame, removed, self.dynamic.areas[o],
                                                self.dynamic.colours[o]))
            log.info("map: object %d (%s) confirmed dynamic at keyframe %d (frame %d); %d Gaussians removed",
                     o, cls, kf.ordinal, kf.frame, removed)
        if confirmed and self.cfg.reseed_after_removal:
            # what the removed object hid from later views was not seeded then (the map rendered it
            # opaque there): the keyframes so far seed again where the map is now empty
            for earlier in self.inputs.keyframes[: kf.ordinal + 1]:
                self.grow(earlier)

    def clean(self) -> dict[str, int]:
        """Take the high-p_i Gaussians out of the static map (into result.dynamic) and drop the floaters."""
        cfg = self.cfg
        out = {"dynamic": 0, "floaters": 0, "hidden": 0, "free_space": 0}
        if not len(self.gmap):
            return out
        if cfg.use_pruning and cfg.static_max_prob < 1.0:
            rows = self.gmap.extract(self.gmap.attrs["prob"] > cfg.static_max_prob)
            out["dynamic"] = len(rows["means"])
            if out["dynamic"]:
                self.result.dynamic.append(rows)
        if cfg.min_views and len(self.gmap):
            out["floaters"] = self.gmap.remove(floaters(self.gmap.params["means"], self.inputs.keyframes, self.intr,
                                                        cfg.min_views, cfg.far_factor))
        if cfg.free_space_margin > 0 and len(self.gmap):
            out["free_space"] = self.gmap.remove(free_space(self.gmap.params["means"], self.inputs.keyframes, self.intr,
                                                            cfg.free_space_margin, cfg.static_max_prob,
                                                            vote=cfg.free_space_vote))
        if cfg.hidden_margin > 0 and len(self.gmap):
            out["hidden"] = self.gmap.remove(self.hidden(cfg.hidden_margin))
        return out

    def hidden(self, margin: float) -> Tensor:
        """[N] bool: Gaussians behind the map's own surface at every keyframe (cleanup.hidden)."""
        views = []
        for kf in self.inputs.keyframes:
            r = self.render(kf)
            views.append((kf.c2w, r.depth, r.alpha, r.top_index))
        return hidden(self.gmap.params["means"], views, self.intr, margin)

    def fine_pass(self) -> int:
        """Coarse to fine: the mapper moves to the finer keyframes (`self.fine`, map.fine_scale) for good and runs
        fine_iters iterations over all of them (window_size random keyframes each), densifying in the first two
        thirds, then the opacity prune. What follows (the clean-up, renders, refine) works at that resolution."""
        cfg = self.cfg
        self.inputs, self.intr, self.fine = self.fine, self.fine.map_intrinsics, None
        if self.post:  # the feedback maps at the new size (map.loss_uses_post reads them)
            h, w = self.intr.height, self.intr.width
            self.post = {k: torch.nn.functional.interpolate(p[None, None], size=(h, w), mode="bilinear",
                                                            align_corners=False)[0, 0] for k, p in self.post.items()}
        its = self.optimise(self.inputs.keyframes, cfg.fine_iters, cfg.fine_iters, "fine",
                            densify_until=(2 * cfg.fine_iters) // 3, resample=True)
        if len(self.gmap):
            self.gmap.remove(self.gmap.opacities < cfg.min_opacity)
        return its

    # ----- the whole run
    def run(self, progress: Callable[[Iterable, int, str], Iterable] = lambda it, total, desc: it) -> MapResult:
        cfg = self.cfg
        kfs = self.inputs.keyframes
        for kf in progress(kfs, len(kfs), "map"):
            t0 = time.perf_counter()
            self.grow(kf)
            self.optimise(self.window(kf.ordinal), cfg.max_iters, cfg.min_iters, kf.ordinal)
            if self.refiner is not None:  # merges relabel before k's object probabilities
                self.refiner.step(self, kf)
            if cfg.feedback_after_pruning:  # the paper's order: P^_k from the map purified at k
                self.prune_objects(kf)
                self.result.prob_post[kf.frame] = self.feedback(kf)
            else:
                self.result.prob_post[kf.frame] = self.feedback(kf)
                self.prune_objects(kf)
            self.result.seconds_per_keyframe.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        cleaned = [self.clean()]
        if sum(cleaned[0].values()):  # seed again where the clean-up left the map empty, never from moving pixels
            for kf in kfs:
                self.grow(kf, max_prob=cfg.static_max_prob if cfg.use_pruning else None)
        if cfg.final_iters and len(kfs):
            self.optimise(kfs, cfg.final_iters, cfg.final_iters, "final", densify_until=(2 * cfg.final_iters) // 3,
                          resample=True)
            if len(self.gmap):  # a last opacity prune; nothing is densified after it
                self.gmap.remove(self.gmap.opacities < cfg.min_opacity)
        if self.fine is not None and cfg.fine_iters and len(kfs):
            t1 = time.perf_counter()
            self.fine_pass()
            self.result.stats["fine_seconds"] = time.perf_counter() - t1
        cleaned.append(self.clean())
        if len(self.gmap) and cfg.static_min_opacity > 0:  # nothing optimises after this: only the faint ones go
            cleaned[-1]["faint"] = self.gmap.remove(self.gmap.opacities < cfg.static_min_opacity)
        self.result.final_seconds = time.perf_counter() - t0
        self.result.stats = {**self.result.stats, "gaussians": len(self.gmap), "scene_scale": self.scene_scale,
                             "dynamic_split": sum(c["dynamic"] for c in cleaned),
                             "floaters_removed": sum(c["floaters"] for c in cleaned),
                             "hidden_removed": sum(c.get("hidden", 0) for c in cleaned),
                             "free_space_removed": sum(c.get("free_space", 0) for c in cleaned),
                             "faint_removed": cleaned[-1].get("faint", 0)}
        return self.result

