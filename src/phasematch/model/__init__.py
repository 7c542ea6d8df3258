"""VQ-PAE of WalkTheDog: a periodic autoencoder with a vector-quantised amplitude.

One encoder/decoder (and one average-pose network) per character, one codebook
shared by all characters. Read the modules leaf to root (listed at the end).

Shapes: B batch, C input channels (3 per joint, local joint velocities),
T window frames, L latent channels, K codebook entries, F spectrum bins.

Conventions (see DESIGN.md section 2 and the supplement, equation 1):
- Window time t_i = (i - T//2) / fps, so the pivot frame sits at t = 0 and the
  window spans -0.5 s..+0.5 s for a 1 s window.
- Phase phi is in cycles, in [0, 1), and ADVANCES with time:
  y(t) ~ b + a cos(2 pi (phi + f t)). The supplement's literal
  atan2(s_y, s_x) runs backwards in time with this convention, so we use
  phi = atan2(-s_y, s_x) / (2 pi); the decoder re-synthesises with the same sign.
- Frequency f is in Hz, f = min_frequency + softplus(mlp(...)): strictly above
  the floor, with a gradient everywhere (no ReLU dead zone), so it cannot
  collapse to 0 Hz (the reference predicts ~0 Hz on most dog frames).
- Power spectrum: a fixed real DFT as a matrix product (ONNX: plain MatMul),
  DC bin dropped (y is not centred before the DFT, so the DC bin is its offset,
  not timing), normalised to sum 1 so the frequency depends on the spectrum's
  shape, not on the scale of y.

Where this departs from the paper, and why (numbers in the session notes of issue 3):
- The frequency starts from the spectral centroid of y's squared power weighted by
  1/bin^centroid_low_bias: the stride's fundamental outweighs its second harmonic, so
  training begins on the stride, not the step (synthetic trot and gallop: 2x before).
- The decoder re-synthesises the motion AROUND the window's mean: its periodic part is
  centred over time and the input's per-channel mean added back. Without the mean the
  only way to reconstruct a mean velocity is f -> 0 (the reference's collapse).
- share_weight: the Jensen-Shannon divergence between the characters' code-usage
  distributions is added to the loss; without it the dog and the human used disjoint
  entries (0 shared of 32) and a human window had no dog curve to land on.
- speed_weight: a linear map shared by all characters predicts log(1 + root speed in leg
  lengths per second) from |A|, so the amplitude space is ordered by speed alike for
  every body (human walks played as idle dogs before).
- code_mask (every entry allowed unless restricted): the entries each character may
  quantise to. `build --shared-codes` narrows them (VQPAE.restrict_codes) so that every
  frame's entry is one the other characters use too (the paper's Table 2 at 100%; here
  training alone leaves the human's runs on entries no dog frame uses).
- advance_weight (off by default, see the field): training also encodes the window
  advance_seconds later and penalises the circular error between its phase and phi + f dt
  (database_builder.train). The reconstruction alone fixes f only loosely inside a 1 s
  window: synthetic quadruped gaits drift to 2x their stride, biped walks settle 16% low.

Modules, leaf to root: `phase` (phase maths), `config` (CharacterSpec, VQPAEConfig),
`layers` (Encoder, Decoder, PowerSpectrum, mlp), `quantizer` (the shared codebook and
usage_divergence), `vqpae` (the model, Encoding, VQPAEOutput). Checkpoints are plain
dicts (`VQPAE.checkpoint_dict`): no class is pickled, so these paths are not in them.
"""

from phasematch.model.config import CharacterSpec, VQPAEConfig
from phasematch.model.layers import Decoder, Encoder, PowerSpectrum, centre_time, mlp
from phasematch.model.phase import (
    TWO_PI,
    atan2,
    manifold_curve,
    manifold_point,
    phase_from_signal,
    window_times,
)
from phasematch.model.quantizer import VectorQuantizer, usage_divergence
from phasematch.model.vqpae import VQPAE, Encoding, VQPAEOutput

__all__ = [
    "TWO_PI",
    "VQPAE",
    "CharacterSpec",
    "Decoder",
    "Encoder",
    "Encoding",
    "PowerSpectrum",
    "VQPAEConfig",
    "VQPAEOutput",
    "VectorQuantizer",
    "atan2",
    "centre_time",
    "manifold_curve",
    "manifold_point",
    "mlp",
    "phase_from_signal",
    "usage_divergence",
    "window_times",
]
