"""Training: state, Optax optimiser and schedule, ground truth per batch, the sharded train step.

One jitted `train_step(state, batch) -> (state, metrics)` over a 1-D `data` mesh: the batch is
sharded along its first axis, parameters and optimiser state are replicated, the state is
donated. BatchNorm statistics are computed over the global batch (XLA inserts the reduction).
The step's PRNG key is `fold_in(state.rng, state.step)`, so a resumed run draws the same keys.

Batch layout (numpy on the host, global arrays on the mesh):
    image0, image1  [B, H, W] float32 in [0, 1]
    mask0, mask1    [B, H/8, W/8] bool, optional padding masks (fed to the model and the GT)
    gt_mask0/1      [B, H/8, W/8] bool, optional GT-only masks (synthetic warps: cells from the source)
    and either      H_0to1 [B, 3, 3]                                   (homography GT)
    or              depth0/1 [B, H, W], K0/K1 [B, 3, 3], T_0to1/T_1to0 [B, 4, 4]   (depth + pose GT)
                    with depth in the (resized) image frame and K for that frame: `data.sources`
                    brings MegaDepth's native-resolution depth into the image frame.

TopicFM+ (generation 'plus'): the 'sym_epi' fine loss also gets the pairs' geometry (`pair_geometry`:
the homography, or F from K0, K1, T_0to1), and the detector temperature follows the step
(`detector_temperature`, cfg.loss.detector_temperature_*; constant 0.1 by default).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from topicfm_jax.config import COARSE_STRIDE, LossConfig, ModelConfig, TrainConfig
from topicfm_jax.losses import fine_type_of, fundamental_from_pose, total_loss
from topicfm_jax.models.fine import DETECTOR_TEMPERATURE
from topicfm_jax.models.topicfm import TopicFM, init_variables
from topicfm_jax.parallel import batch_sharding, replicated
from topicfm_jax.supervision import CoarseGT, depth_pose_gt, homography_gt
from topicfm_jax.utils.conv_library import compiler_options


@struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array  # uint32[2] base key


def learning_rate_schedule(tc: TrainConfig) -> optax.Schedule:
    """Linear warm-up from warmup_ratio * lr over warmup_steps, then x gamma at each milestone."""
    lr = tc.base_lr
    warm = optax.linear_schedule(tc.warmup_ratio * lr, lr, max(tc.warmup_steps, 1))
    decay = optax.piecewise_constant_schedule(lr, {int(m): tc.gamma for m in tc.milestones})

    def schedule(step):
        return jnp.where(step < tc.warmup_steps, warm(step), decay(step))

    return schedule


# The parameters that only the fine stage uses: the fine network and the backbone's decoder levels
# below 1/8 (they make the 1/2 map from the 1/8 one; the encoder's layer1/layer2 also feed the coarse map).
FINE_STAGE = {
    "networks": ("loftr_fine", "fine_net"),
    "backbone": ("layer2_outconv", "layer2_outconv2", "layer1_outconv", "layer1_outconv2"),
}


def fine_stage_mask(params) -> Any:
    """A pytree of bools like `params`: True on the fine stage's own parameters (FINE_STAGE)."""
    def top(name, sub):
        if name == "backbone":
            return {k: jax.tree.map(lambda _, f=k in FINE_STAGE["backbone"]: f, v) for k, v in sub.items()}
        return jax.tree.map(lambda _, f=name in FINE_STAGE["networks"]: f, sub)

    return {k: top(k, v) for k, v in params.items()}


def make_optimizer(tc: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clipping, then AdamW (decoupled weight decay) on the schedule; with
    `tc.fine_lr_scale` != 1 the fine stage's updates are then scaled by it (its own learning rate).
    The optimiser state has one more (empty) entry then, so `resume.check_resumable` keeps a run on
    one side of 1."""
    parts = [optax.clip_by_global_norm(tc.grad_clip),
             optax.adamw(learning_rate_schedule(tc), weight_decay=tc.weight_decay)]
    if tc.fine_lr_scale != 1.0:
        parts.append(optax.masked(optax.scale(tc.fine_lr_scale), fine_stage_mask))
    return optax.chain(*parts)


def create_state(cfg: ModelConfig, tc: TrainConfig, variables=None) -> TrainState:
    key = jax.random.PRNGKey(tc.seed)
    if variables is None:
        variables = init_variables(cfg, jax.random.fold_in(key, 1))
    tx = make_optimizer(tc)
    params = variables["params"]
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        batch_stats=variables["batch_stats"],
        opt_state=tx.init(params),
        rng=key,
    )


def ground_truth(batch, hw0_c, hw1_c) -> CoarseGT:
    """Coarse GT of a batch, from a homography or from depth + pose (see the module doc)."""
    m0 = batch.get("gt_mask0", batch.get("mask0"))
    m1 = batch.get("gt_mask1", batch.get("mask1"))
    if "H_0to1" in batch:
        return homography_gt(batch["H_0to1"], hw0_c, hw1_c, m0, m1)
    need = ("depth0", "depth1", "K0", "K1", "T_0to1", "T_1to0")
    missing = [k for k in need if k not in batch]
    if missing:
        raise KeyError(f"a training batch needs H_0to1, or {list(need)}; missing {missing} (keys: {sorted(batch)})")
    return depth_pose_gt(batch["depth0"], batch["depth1"], batch["K0"], batch["K1"], batch["T_0to1"],
                         batch["T_1to0"], hw0_c, hw1_c, m0, m1)


def pair_geometry(batch) -> dict:
    """The pairs' GT geometry for the 'sym_epi' fine loss: {'H_0to1': [B, 3, 3]} for homography batches,
    else {'F_0to1': [B, 3, 3]}, the fundamental matrix of K0, K1, T_0to1 (`losses.fundamental_from_pose`)."""
    if "H_0to1" in batch:
        return {"H_0to1": jnp.asarray(batch["H_0to1"], jnp.float32)}
    missing = [k for k in ("K0", "K1", "T_0to1") if k not in batch]
    if missing:
        raise KeyError(f"the 'sym_epi' fine loss needs H_0to1, or K0, K1 and T_0to1; missing {missing}")
    return {"F_0to1": fundamental_from_pose(batch["K0"], batch["K1"], batch["T_0to1"])}


def temperature_scheduled(lc: LossConfig) -> bool:
    """Whether the detector temperature changes in training (else it is the test-time 0.1 throughout)."""
    return lc.detector_temperature_steps > 0 and lc.detector_temperature_start != DETECTOR_TEMPERATURE


def detector_temperature(lc: LossConfig, step) -> jax.Array:
    """TopicFM+'s detector softmax temperature at optimiser step `step` (an int or a traced int32).

    From T0 = lc.detector_temperature_start to T1 = 0.1 (the test-time value) over
    N = lc.detector_temperature_steps steps, with t = min(step / N, 1): 'linear' T0 + (T1 - T0) t,
    'exponential' T0 (T1 / T0)^t; 0.1 from step N on, and throughout when not `temperature_scheduled`.
    """
    end = jnp.float32(DETECTOR_TEMPERATURE)
    if not temperature_scheduled(lc):
        return end
    start = jnp.float32(lc.detector_temperature_start)
    t = jnp.clip(jnp.asarray(step, jnp.float32) / lc.detector_temperature_steps, 0.0, 1.0)
    if lc.detector_temperature_decay == "linear":
        value = start + (end - start) * t
    else:
        value = start * (end / start) ** t
    return jnp.where(t >= 1.0, end, value)  # exactly 0.1 from step N on


def with_detector_temperature(params, temperature):
    """TopicFM+ params whose detector, run at the model's fixed temperature 0.1, acts as at `temperature`.

    The detector ends in a Linear layer (fine_net/detector_1) and its scores enter only
    softmax(score_map0 / 0.1); scaling that layer's kernel and bias by c = 0.1 / T gives
    softmax(score_map0 / T) exactly, and differentiating through the scaling gives the gradients of
    the model at temperature T. (score_map0 in the outputs is then the scaled score.)
    """
    fine = params["fine_net"]
    if "detector_1" not in fine or set(fine["detector_1"]) != {"kernel", "bias"}:
        raise KeyError(f"TopicFM+ params lack fine_net/detector_1 {{kernel, bias}}; fine_net holds {sorted(fine)}")
    c = (jnp.float32(DETECTOR_TEMPERATURE) / temperature).astype(fine["detector_1"]["kernel"].dtype)
    det = {k: v * c for k, v in fine["detector_1"].items()}
    return {**params, "fine_net": {**fine, "detector_1": det}}


def _coarse_hw(image):
    return image.shape[1] // COARSE_STRIDE, image.shape[2] // COARSE_STRIDE


def loss_and_aux(params, batch_stats, batch, rng, cfg: ModelConfig, step=None):
    """(loss, (metrics, new batch_stats)) of one batch. `step` (int or traced int32; None = 0) sets
    TopicFM+'s detector temperature when cfg.loss schedules it (`detector_temperature`)."""
    hw0_c, hw1_c = _coarse_hw(batch["image0"]), _coarse_hw(batch["image1"])
    gt = ground_truth(batch, hw0_c, hw1_c)
    scheduled = cfg.plus and temperature_scheduled(cfg.loss)
    if scheduled:
        temperature = detector_temperature(cfg.loss, 0 if step is None else step)
        params = with_detector_temperature(params, temperature)
    out, mutated = TopicFM(cfg).apply(
        {"params": params, "batch_stats": batch_stats},
        batch["image0"][..., None], batch["image1"][..., None], batch.get("mask0"), batch.get("mask1"), rng, gt,
        method=TopicFM.forward_train, mutable=["batch_stats"],
    )
    geometry = pair_geometry(batch) if fine_type_of(cfg) == "sym_epi" else None
    loss, metrics = total_loss(out, gt, cfg, geometry)
    if scheduled:
        metrics = dict(metrics, detector_temperature=temperature)
    return loss, (metrics, mutated["batch_stats"])


def train_step(state: TrainState, batch, cfg: ModelConfig, tc: TrainConfig):
    """One optimiser step. Pure; jit it with `jit_train_step`."""
    rng = jax.random.fold_in(state.rng, state.step)
    (_, (metrics, batch_stats)), grads = jax.value_and_grad(loss_and_aux, has_aux=True)(
        state.params, state.batch_stats, batch, rng, cfg, state.step
    )
    tx = make_optimizer(tc)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = dict(metrics, lr=learning_rate_schedule(tc)(state.step), grad_norm=optax.tree.norm(grads))
    new = state.replace(step=state.step + 1, params=params, batch_stats=batch_stats, opt_state=opt_state)
    return new, metrics


def jit_train_step(cfg: ModelConfig, tc: TrainConfig, mesh):
    """`train_step` jitted over `mesh`: batch P('data'), state P() (replicated) and donated; the
    convolutions run with `cfg.backbone.conv_library` (`utils.conv_library.compiler_options`)."""
    rep, data = replicated(mesh), batch_sharding(mesh)
    return jax.jit(
        functools.partial(train_step, cfg=cfg, tc=tc),
        in_shardings=(rep, data),
        out_shardings=(rep, rep),
        donate_argnums=(0,),
        compiler_options=compiler_options(cfg.backbone.conv_library, mesh.devices.flat[0].platform),
    )


def variables_of(state: TrainState) -> dict:
    return {"params": state.params, "batch_stats": state.batch_stats}
