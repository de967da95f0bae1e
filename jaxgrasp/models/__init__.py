"""Shape completion (3DSGrasp / PoinTr in Flax NNX) with Monte Carlo dropout uncertainty.

  cfg = get_config("small")                  # presets: paper, small, tiny
  model = init_model(cfg, seed=0)            # or load_checkpoint(default_checkpoint_dir())
  result = complete(model, partial_xyz, key) # mean (D, 3), std (D,), is_input, ... (meters)

Pure pieces for jitted training and evaluation: `nnx.split(model)` -> (graphdef, params),
`apply(graphdef, params, points_norm, key, deterministic)`, `encode_apply`, `decode_apply`,
`mc_decode`, and `fit_normalization` / `normalize` / `denormalize` for the network frame.
"""

from jaxgrasp.models.checkpoint import default_checkpoint_dir, load_checkpoint, save_checkpoint
from jaxgrasp.models.config import PRESETS, CompletionConfig, get_config
from jaxgrasp.models.inference import (
    CompletionResult,
    complete,
    complete_batch,
    denormalize,
    fit_normalization,
    normalize,
    prepare_partial,
    sample_indices,
)
from jaxgrasp.models.pointr import (
    CompletionNet,
    EncoderState,
    apply,
    count_params,
    decode_apply,
    encode_apply,
    init_model,
    mc_decode,
)

__all__ = [
    "PRESETS",
    "CompletionConfig",
    "CompletionNet",
    "CompletionResult",
    "EncoderState",
    "apply",
    "complete",
    "complete_batch",
    "count_params",
    "decode_apply",
    "default_checkpoint_dir",
    "denormalize",
    "encode_apply",
    "fit_normalization",
    "get_config",
    "init_model",
    "load_checkpoint",
    "mc_decode",
    "normalize",
    "prepare_partial",
    "sample_indices",
    "save_checkpoint",
]
