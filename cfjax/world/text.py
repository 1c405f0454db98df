"""Scene captions and a frozen, seeded text encoder: the stand-in for VLM hidden states.

The real system reads the last hidden layer of a driving VLM (ReCogDrive-VLM-2B, a sequence of
~2800 tokens x 1536 per scene). Here a caption of the scene's semantics is written from
templates and encoded by a small transformer whose weights are drawn from a fixed seed and
never trained. It is a **stand-in**: it carries the caption's words (traffic-light state, road
closure, construction zone, brake lights) in a (length, dim) sequence with the same interface
as a real cache (any length, a mask, any dim, 1536 included); it does not understand anything.

Encoder (pre-LayerNorm, `layers` blocks, `heads` heads, width D):
    tokens: word -> 1 + crc32(word) mod (vocab - 1), 0 = beginning of sequence;
    h0 = E[token] + sincos(position);
    h  = h + MHA(LN(h)) (keys masked to the caption);  h = h + W2 gelu(W1 LN(h));
    out = LN(h), shape (L, D) with L = 1 + number of words.
"""

from __future__ import annotations

import re
import zlib

import numpy as np

from cfjax.world.scenes import LEFT, LIGHT_GREEN, LIGHT_RED, RIGHT, STRAIGHT, UNKNOWN

DIRECTION = {LEFT: "left", STRAIGHT: "straight", RIGHT: "right", UNKNOWN: "unknown"}


def caption(semantics: dict, scene_type: str, command: int, route_exit: int | None, rng) -> str:
    """A short description of what the expert must obey, from templates with variations."""

    def pick(*options):
        return options[int(rng.integers(len(options)))]

    parts = []
    parts.append(
        {
            "straight": pick("A straight urban road.", "Driving on a straight road."),
            "curve": pick("The road curves ahead.", "A curved road."),
            "junction": pick("Approaching a junction.", "An intersection ahead."),
            "merge": pick("The ego lane ends and merges left.", "Lane merge ahead."),
            "blocked": pick("The ego lane is blocked ahead.", "An obstacle blocks the lane."),
        }[scene_type]
    )
    if command != UNKNOWN:
        parts.append(
            pick("Navigation says go {}.", "Planned direction: {}.").format(DIRECTION[command])
        )
    light = semantics.get("traffic_light", 0)
    if light == LIGHT_RED:
        parts.append(pick("The traffic light is red, stop at the line.", "Red light ahead."))
    elif light == LIGHT_GREEN:
        parts.append(pick("The traffic light is green.", "Green light, proceed."))
    closed = semantics.get("closed_exit", -1)
    if closed >= 0 and route_exit is not None and route_exit >= 0:
        parts.append(
            pick(
                "Road closed sign: the {} exit is closed, take the {} exit.",
                "The road {} is closed; detour {}.",
            ).format(DIRECTION[closed], DIRECTION[route_exit])
        )
    if semantics.get("hazard", False):
        ahead = semantics.get("hazard_distance", 0.0)
        if semantics.get("obstacle") == "road works":
            parts.append(
                pick(
                    "Road works close your lane {:.0f} metres ahead, speed limit 30 km/h.",
                    "Construction zone with workers in your lane in {:.0f} m, slow to 30.",
                ).format(ahead)
            )
        else:
            parts.append(
                pick(
                    "Stalled truck {:.0f} metres ahead in your lane.",
                    "A broken-down vehicle blocks your lane {:.0f} m ahead.",
                ).format(ahead)
            )
    if semantics.get("lead_braking", False):
        parts.append(pick("The car ahead is braking.", "Brake lights on the lead vehicle."))
    change = semantics.get("lane_change", 0)
    if change:
        parts.append("Change to the {} lane.".format("left" if change > 0 else "right"))
    elif scene_type == "blocked":
        parts.append(pick("No free lane, wait behind it.", "Stop behind the obstacle."))
    return " ".join(parts)


def tokenize(text: str, vocab: int) -> np.ndarray:
    """Word ids (1 + L_words,) with 0 as beginning of sequence."""
    words = re.findall(r"[a-z]+|\d+", text.lower())
    return np.array([0] + [1 + zlib.crc32(w.encode()) % (vocab - 1) for w in words], np.int32)


def _layer_norm(x: np.ndarray) -> np.ndarray:
    mu = x.mean(-1, keepdims=True)
    var = x.var(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + 1e-5)


class FrozenTextEncoder:
    """Seeded random transformer (numpy, float32); the same seed always gives the same weights."""

    def __init__(self, dim: int = 64, layers: int = 2, heads: int = 4, vocab: int = 4096,
                 seed: int = 0):  # fmt: skip
        if dim % heads:
            raise ValueError(f"FrozenTextEncoder: dim {dim} is not divisible by heads {heads}")
        self.dim, self.heads, self.vocab = dim, heads, vocab
        rng = np.random.default_rng(np.random.SeedSequence([seed, dim, layers, heads, vocab]))

        def w(*shape):
            return (rng.standard_normal(shape) / np.sqrt(shape[0])).astype(np.float32)

        self.embed = rng.standard_normal((vocab, dim)).astype(np.float32)
        self.blocks = [(w(dim, 3 * dim), w(dim, dim), w(dim, 4 * dim), w(4 * dim, dim))
                       for _ in range(layers)]  # fmt: skip

    def _positions(self, length: int) -> np.ndarray:
        pos = np.arange(length)[:, None]
        freq = np.exp(-np.log(10000.0) * np.arange(0, self.dim, 2) / self.dim)[None]
        pe = np.zeros((length, self.dim), np.float32)
        pe[:, 0::2] = np.sin(pos * freq)
        pe[:, 1::2] = np.cos(pos * freq)
        return pe

    def encode(self, texts: list[str]) -> list[np.ndarray]:
        """Hidden states (L_i, D) float32 for each text, each encoded on its own.

        Why one text at a time, not padded into one batch: a padded text's states depended
        on its batch-mates in the last bits on some CPUs (BLAS kernels picked by the padded
        shape), so a data set's bytes would have depended on how its captions were grouped.
        """
        return [self._encode_one(tokenize(t, self.vocab)) for t in texts]

    def _encode_one(self, ids: np.ndarray) -> np.ndarray:
        length = len(ids)
        h = self.embed[ids] + self._positions(length)
        hd = self.dim // self.heads
        for wqkv, wo, w1, w2 in self.blocks:
            qkv = _layer_norm(h) @ wqkv
            q, k, v = np.split(qkv.reshape(length, 3, self.heads, hd), 3, axis=1)
            q, k, v = (x[:, 0].transpose(1, 0, 2) for x in (q, k, v))  # (H, L, hd)
            logits = q @ k.transpose(0, 2, 1) / np.sqrt(hd)
            logits -= logits.max(-1, keepdims=True)
            att = np.exp(logits)
            att /= att.sum(-1, keepdims=True)
            ctx = (att @ v).transpose(1, 0, 2).reshape(length, self.dim)
            h = h + ctx @ wo
            u = _layer_norm(h) @ w1
            gelu = 0.5 * u * (1.0 + np.tanh(0.7978845608 * (u + 0.044715 * u**3)))
            h = h + gelu @ w2
        return _layer_norm(h).astype(np.float32)
