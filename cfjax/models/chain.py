"""The Chain: latent-autoregressive trajectory decoders with DrivoR-style refinement.

One AR decoder (release `decoders/decoder_traj/ar.py::AutoregressiveTrajectoryDecoder`)
turns K mode tokens h (B, K, D) into K
proposals (B, K, P, 3). For t = 0 .. P-1, from s = (0, 0, 0) and v = v0:

    q   = h + MLP_t(sincos(t)) + StateEmbed(stop_gradient(s))
    q   = LN(q + MHA(q, scene, scene));   q = LN(q + FFN(q))
    u   = clip(Head(q), -100, 100)                   (a [m/s^2], omega [rad/s])
    s, v = unicycle_step(s, v, u, dt)                (differentiable, not detached)
    h   = LN(GRUCell(input=q, hidden=h))

Time is a `lax.scan`; the K modes ride along as a batch axis. The scene keys / values are
projected once, outside the scan. With a bfloat16 compute dtype the latent h, q and the
attention run in bfloat16, while the kinematic state (s, v) and the controls u stay in
float32: the rollout integrates P steps and would accumulate bfloat16 rounding.

The multi-stage `Chain` (release `TrajectoryDecoder` without its diffusion decoder):
tokens = ego_token + init_feature (K learned queries); proposal_list[0] = AR_0(tokens); a
`ref_num`-layer refiner runs on the tokens (not on the proposals) and
proposal_list[i+1] = AR_{i+1}(refiner layer i output). Every AR decoder restarts from s = 0,
v0. The refiner layers and the AR decoders are each one module with stacked parameters
(`layers.stack_layers`): the refiner is a `lax.scan` over its layers, and since no AR decoder
feeds another, the S = ref_num + 1 decoders run at once, vmapped over their weights and
inputs.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import nnx, struct
from jax import lax
from jaxtyping import Array, Bool, Float

from cfjax.kinematics import EGO_WHEELBASE, MIN_SPEED0, unicycle_step, wrap_angle
from cfjax.kinematics.datatypes import EGO_STATUS_DIM
from cfjax.models.layers import (
    MLP,
    GRUCell,
    MultiheadAttention,
    TransformerBlock,
    at_least_f32,
    cast,
    check_compute_dtype,
    compute_dtype,
    gelu,
    layer_norm,
    linear,
    map_layers,
    scan_layers,
    sincos_embedding,
    split_key,
    stack_layers,
)


@dataclasses.dataclass(frozen=True)
class ChainConfig:
    """Sizes and options of the Chain (defaults: the release's stage-2 YAML).

    num_heads: AR cross-attention heads (`tf_num_head`, unset in the YAML -> 8).
    refiner_num_heads: heads of the DrivoR refiner (`refiner_num_heads`, 1 in the YAML).
    num_refiner_layers: `ref_num`; the Chain has num_refiner_layers + 1 AR decoders.
    xy_scale: factor on (x, y) inside the state embedding (1.0 as the release builds it).
    dropout_rate: AR decoder dropout (the release uses 0.1 when `tf_dropout` is unset).
    control_init_gain: Xavier gain of the control head's last layer (release 0.01).
    kinematics: "unicycle" (the release: controls are (a, omega)) or "bicycle" (controls
      are (a, steering angle), clipped to +-max_steer, omega = 0.5 (v + v') tan(delta) / L,
      as `kinematics.rollout_bicycle_chain`).
    dtype: compute dtype of the latent tokens and matmuls, "float32" or "bfloat16" (parameters,
      poses, speeds and controls stay float32; `layers.compute_dtype`).
    """

    d_model: int = 256
    d_ffn: int = 1024
    num_heads: int = 8
    num_modes: int = 64
    num_poses: int = 8
    num_refiner_layers: int = 4
    refiner_num_heads: int = 1
    dt: float = 0.5
    xy_scale: float = 1.0
    control_clamp: float = 100.0
    dropout_rate: float = 0.1
    control_init_gain: float = 0.01
    kinematics: str = "unicycle"
    wheelbase: float = EGO_WHEELBASE
    max_steer: float = 1.0471975511965976  # pi / 3
    dtype: str = "float32"

    def __post_init__(self):
        check_compute_dtype(self.dtype, "ChainConfig")
        for name in (
            "d_model",
            "d_ffn",
            "num_heads",
            "num_modes",
            "num_poses",
            "refiner_num_heads",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ChainConfig.{name}: got {value!r}, wanted an integer >= 1")
        if self.num_refiner_layers < 0:
            raise ValueError(
                f"ChainConfig.num_refiner_layers: got {self.num_refiner_layers}, wanted >= 0"
            )
        for name in ("dt", "wheelbase", "max_steer", "control_clamp"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"ChainConfig.{name}: got {value!r}, wanted a finite number > 0")
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ValueError(f"ChainConfig.dropout_rate: got {self.dropout_rate}, wanted [0, 1)")
        if self.kinematics not in ("unicycle", "bicycle"):
            raise ValueError(
                f"ChainConfig.kinematics: got {self.kinematics!r}, wanted 'unicycle' or 'bicycle'"
            )


@struct.dataclass
class ARDecoderOutput:
    """One AR decoder's rollout (B batch, K modes, P poses, D width).

    poses (B, K, P, 3): (x [m], y [m], heading [rad] in (-pi, pi]) after each step.
    controls (B, K, P, 2): (a [m/s^2], omega [rad/s]) after the clamp; controls_raw before it.
    speed_before / speed_after (B, K, P): speed [m/s] entering / leaving each step.
    queries (B, K, P, D): q_t after the cross-attention + FFN block.
    hiddens (B, K, P, D): latent h after the GRU + LayerNorm at each step.
    state_embeds (B, K, P, D): StateEmbed(previous state) added at each step.
    The (B, K, P, D) latents are in the compute dtype; poses, controls and speeds in at least
    float32.
    """

    poses: Float[Array, "B K P 3"]
    controls: Float[Array, "B K P 2"]
    controls_raw: Float[Array, "B K P 2"]
    speed_before: Float[Array, "B K P"]
    speed_after: Float[Array, "B K P"]
    queries: Float[Array, "B K P D"]
    hiddens: Float[Array, "B K P D"]
    state_embeds: Float[Array, "B K P D"]


@struct.dataclass
class ChainOutput:
    """The Chain's proposals (S = num_refiner_layers + 1 stages, R = num_refiner_layers).

    proposal_list (S, B, K, P, 3): every stage's proposals; proposals = proposal_list[-1].
    controls_list (S, B, K, P, 2): the clamped controls of every stage.
    mode_tokens (B, K, D): ego_token + init_feature, the input of AR_0 and of the refiner.
    refiner_tokens (R, B, K, D): the output of every refiner layer.
    Proposals and controls are in at least float32, the tokens in the compute dtype.
    """

    proposal_list: Float[Array, "S B K P 3"]
    controls_list: Float[Array, "S B K P 2"]
    mode_tokens: Float[Array, "B K D"]
    refiner_tokens: Float[Array, "R B K D"]

    @property
    def proposals(self) -> Float[Array, "B K P 3"]:
        return self.proposal_list[-1]


def initial_speed(
    ego_status: Float[Array, "B 11"] | None, batch: int, dtype=jnp.float32
) -> Float[Array, " B"]:
    """v0 = max(||(vx, vy)||, 1e-4), the magnitude of ego status columns 3:5; 1e-4 if None."""
    if ego_status is None:
        return jnp.full((batch,), MIN_SPEED0, dtype)
    if ego_status.shape[-1] != EGO_STATUS_DIM:
        raise ValueError(
            f"ego_status: got shape {ego_status.shape}, wanted (B, {EGO_STATUS_DIM}) "
            "= [x, y, heading, vx, vy, ax, ay, command one-hot (4)]"
        )
    return jnp.maximum(jnp.linalg.norm(ego_status[..., 3:5], axis=-1), MIN_SPEED0)


class StateEmbed(nnx.Module):
    """Linear(3 -> D) -> LayerNorm -> GELU -> Linear(D -> D) of [x s, y s, wrap(theta)]."""

    def __init__(
        self,
        d_model: int,
        *,
        xy_scale: float = 1.0,
        dtype: jnp.dtype | None = None,
        rngs: nnx.Rngs,
    ):
        self.fc1 = linear(3, d_model, dtype=dtype, rngs=rngs)
        self.norm = layer_norm(d_model, dtype=dtype, rngs=rngs)
        self.fc2 = linear(d_model, d_model, dtype=dtype, rngs=rngs)
        self.xy_scale = xy_scale

    def __call__(self, pose: Float[Array, "... 3"]) -> Float[Array, "... D"]:
        u = jnp.concatenate([pose[..., :2] * self.xy_scale, wrap_angle(pose[..., 2:3])], axis=-1)
        return self.fc2(gelu(self.norm(self.fc1(u))))


class ARDecoder(nnx.Module):
    """One latent-autoregressive trajectory decoder (see the module docstring)."""

    def __init__(self, config: ChainConfig, *, rngs: nnx.Rngs):
        d = config.d_model
        self.config = config
        dtype = self.dtype = compute_dtype(config.dtype)
        self.time_mlp = MLP(d, d, d, activation=jax.nn.silu, dtype=dtype, rngs=rngs)
        self.state_embed = StateEmbed(d, xy_scale=config.xy_scale, dtype=dtype, rngs=rngs)
        self.cross_attn = MultiheadAttention(
            d, config.num_heads, dropout_rate=config.dropout_rate, dtype=dtype, rngs=rngs
        )
        self.cross_norm = layer_norm(d, dtype=dtype, rngs=rngs)
        self.ffn = MLP(d, config.d_ffn, d, dropout_rate=config.dropout_rate, dtype=dtype, rngs=rngs)
        self.ffn_norm = layer_norm(d, dtype=dtype, rngs=rngs)
        self.hidden_update = GRUCell(d, d, dtype=dtype, rngs=rngs)
        self.hidden_norm = layer_norm(d, dtype=dtype, rngs=rngs)
        # Small control head: a near-zero (a, omega) at init lets the rollout start as
        # constant-speed straight driving at v0.
        self.delta_head = MLP(d, d, 2, activation=gelu, dtype=dtype, rngs=rngs)
        gain = config.control_init_gain
        init = jax.nn.initializers.variance_scaling(gain**2, "fan_avg", "uniform")
        self.delta_head.fc2.kernel[...] = init(rngs.params(), (d, 2))

    def step(
        self,
        pose: Float[Array, "... 3"],
        speed: Float[Array, "..."],
        controls: Float[Array, "... 2"],
    ) -> tuple[Float[Array, "... 3"], Float[Array, "..."]]:
        """One kinematic step of the configured model (see `ChainConfig.kinematics`)."""
        cfg = self.config
        if cfg.kinematics == "bicycle":
            accel = controls[..., 0]
            steer = jnp.clip(controls[..., 1], -cfg.max_steer, cfg.max_steer)
            speed_next = jnp.maximum(speed + accel * cfg.dt, 0.0)
            yaw_rate = 0.5 * (speed + speed_next) * jnp.tan(steer) / cfg.wheelbase
            controls = jnp.stack([accel, yaw_rate], -1)
        return unicycle_step(pose, speed, controls, cfg.dt)

    def time_embedding(self) -> Float[Array, "P D"]:
        """MLP_t(sincos(t)) for t = 0 .. P-1."""
        t = jnp.arange(self.config.num_poses, dtype=jnp.float32)
        return self.time_mlp(sincos_embedding(t, self.config.d_model))

    def __call__(
        self,
        mode_tokens: Float[Array, "B K D"],
        scene: Float[Array, "B N D"],
        ego_status: Float[Array, "B 11"] | None = None,
        scene_mask: Bool[Array, "B N"] | None = None,
        dropout_key: jax.Array | None = None,
    ) -> ARDecoderOutput:
        """Roll out K proposals from the mode tokens.

        Args:
          mode_tokens: (B, K, D) initial latent h per mode.
          scene: (B, N, D) scene tokens (cross-attention keys / values).
          ego_status: (B, 11) or None; only |(vx, vy)| is used, for v0.
          scene_mask: (B, N), True where a scene token is valid (None: all valid).
          dropout_key: PRNG key for training-mode dropout; None evaluates.
        """
        cfg = self.config
        batch, num_modes, _ = mode_tokens.shape
        if scene.shape[0] != batch or scene.shape[-1] != cfg.d_model:
            raise ValueError(
                f"ARDecoder: scene has shape {scene.shape}, wanted ({batch}, N, {cfg.d_model})"
            )
        # The K modes are the query axis: each mode attends to its sample's scene tokens
        # independently, and the keys / values are projected once for all steps.
        keys, values = self.cross_attn.project_kv(scene)
        # The latent h is the scan carry: it must enter in the compute dtype it leaves in.
        mode_tokens = cast(mode_tokens, self.dtype)
        # The kinematic state stays in at least float32 whatever the compute dtype.
        state_dtype = jnp.promote_types(mode_tokens.dtype, jnp.float32)
        speed0 = initial_speed(ego_status, batch, state_dtype)
        speed = jnp.broadcast_to(speed0[:, None], (batch, num_modes))
        pose = jnp.zeros((batch, num_modes, 3), state_dtype)
        step_keys = None if dropout_key is None else jax.random.split(dropout_key, cfg.num_poses)

        def step(carry, xs):
            h, pose, speed = carry
            time_emb, key = xs
            key_attn, key_ffn = split_key(key, 2)
            state_emb = self.state_embed(lax.stop_gradient(pose))
            q = h + time_emb[None, None] + state_emb  # time_emb (D,) as (1, 1, D)
            q = self.cross_norm(q + self.cross_attn.attend(q, keys, values, scene_mask, key_attn))
            q = self.ffn_norm(q + self.ffn(q, key_ffn))
            raw = at_least_f32(self.delta_head(q))
            controls = jnp.clip(raw, -cfg.control_clamp, cfg.control_clamp)
            pose_next, speed_next = self.step(pose, speed, controls)
            h_next = self.hidden_norm(self.hidden_update(q, h))
            out = (pose_next, controls, raw, speed, speed_next, q, h_next, state_emb)
            return (h_next, pose_next, speed_next), out

        _, outs = lax.scan(step, (mode_tokens, pose, speed), (self.time_embedding(), step_keys))
        # scan stacks time first: (P, B, K, ...) -> (B, K, P, ...)
        outs = [jnp.moveaxis(x, 0, 2) for x in outs]
        return ARDecoderOutput(*outs)


class Chain(nnx.Module):
    """K learned mode queries, AR_0, then `num_refiner_layers` x (refiner layer, AR_{i+1})."""

    def __init__(self, config: ChainConfig, *, rngs: nnx.Rngs):
        self.config = config
        dtype = self.dtype = compute_dtype(config.dtype)
        self.init_feature = nnx.Param(
            jax.random.normal(rngs.params(), (config.num_modes, config.d_model))
        )
        # stacked (num_refiner_layers, ...) and (num_refiner_layers + 1, ...) parameters;
        # no refiner (None) when num_refiner_layers is 0
        d, heads, n = config.d_model, config.refiner_num_heads, config.num_refiner_layers
        self.trajectory_transformer = stack_layers(
            lambda r: TransformerBlock(d, heads, dtype=dtype, rngs=r), n, rngs
        )
        self.ar_decoders = stack_layers(
            lambda r: ARDecoder(config, rngs=r), config.num_refiner_layers + 1, rngs
        )

    def __call__(
        self,
        ego_token: Float[Array, "B 1 D"],
        scene: Float[Array, "B N D"],
        ego_status: Float[Array, "B 11"] | None = None,
        scene_mask: Bool[Array, "B N"] | None = None,
        dropout_key: jax.Array | None = None,
    ) -> ChainOutput:
        """Proposals of every stage.

        Args:
          ego_token: (B, 1, D) (or (B, D)) encoded ego status, added to every mode query.
          scene: (B, N, D) scene tokens.
          ego_status: (B, 11) raw ego status, for v0 (None: v0 = 1e-4).
          scene_mask: (B, N), True where a scene token is valid.
          dropout_key: PRNG key for training-mode dropout; None evaluates.
        """
        if ego_token.ndim == 2:
            ego_token = ego_token[:, None]
        mode_tokens = cast(ego_token, self.dtype) + cast(self.init_feature[...], self.dtype)[None]

        def refine(layer, tokens, _):
            tokens = layer(tokens, scene, scene_mask)
            return tokens, tokens

        _, refined = scan_layers(self.trajectory_transformer, refine, mode_tokens)
        if refined is None:
            refined = jnp.zeros((0,) + mode_tokens.shape, mode_tokens.dtype)
        # AR_0 reads the mode tokens, AR_{i+1} the output of refiner layer i
        stage_tokens = jnp.concatenate([mode_tokens[None], refined], axis=0)
        num_stages = self.config.num_refiner_layers + 1
        keys = None if dropout_key is None else jax.random.split(dropout_key, num_stages)

        def decode(decoder, inputs):
            tokens, key = inputs
            out = decoder(tokens, scene, ego_status, scene_mask, key)
            return out.poses, out.controls

        poses, controls = map_layers(self.ar_decoders, decode, (stage_tokens, keys))
        return ChainOutput(
            proposal_list=poses,
            controls_list=controls,
            mode_tokens=mode_tokens,
            refiner_tokens=refined,
        )
