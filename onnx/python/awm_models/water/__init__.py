"""Training the water-filling models (issue 6) from `awm-water-demos` demonstrations.

One concern a module:

* `data` — the daemon's view of a demonstration: the binaries, demonstrations, calibration and
  features via `awm`, windows, frame condition, camera preprocessing, the pitch labels (its
  docstring says step by step how each input is made the way the daemon makes it);
* `models` — the model configurations, the policy_obs variants (the baseline's among them), the
  chunk-predicting policy field, the policy ensemble, the residual world-model field, the builders;
* `training` — `TrainConfig` and the presets, the losses, the three stages, `train`, checkpoints;
* `export` — `export_bundle` (the six graphs, calib.toml, training.json, manifest.json).

The imports go one way: `training` uses `data` and `models`, `export` uses `models`; `data` and
`models` import neither of the others. The package re-exports the names that the rest of the tree
(code and docs) uses as `water.X`; the others are in their modules (`water.training.TrainConfig`).
"""

from .data import (CHUNK_STEP_S, FRAME_COND_MODES, FRAME_S, LOG_PITCH_CENTRE, PHASE_HOLD, REPO, TICK_S,
                   EpisodeData, calibrate, fill_frame_cond, fill_rate_per_s, find_binary, generate_demos,
                   load_demos, pitch_labels, preprocess_images, run_tool, token_pitch, tool_positions, wd)
from .export import BASELINE_NOTES, LOOKAHEAD_NOTES, MAX_BUNDLE_BYTES, POLICY_GRAPHS, PRESENT_NOTES, export_bundle
from .models import (MODEL_CONFIGS, REALTIME_TRAINED, TINY, TOOL_POSITION_SCALE_M, ChunkPolicyField,
                     DeltaPolicyObs, NoLookaheadDeltaPolicyObs, POLICY_VARIANTS, PolicyObs, PresentPolicyObs,
                     ResidualWorldModelField, ToolEmbed, add_tool_position, repeat_present, build_models, build_policy, ensemble_policy)
from .training import (PRESETS, RESUME_KEYS, autoencoder_pitch_loss, check_resumable, chunk_policy_loss,
                       drop_future, load_checkpoint, release_weights, save_checkpoint, train)

__all__ = [
    # data
    "CHUNK_STEP_S", "FRAME_COND_MODES", "FRAME_S", "LOG_PITCH_CENTRE", "PHASE_HOLD", "REPO", "TICK_S",
    "EpisodeData", "calibrate", "fill_frame_cond", "fill_rate_per_s", "find_binary", "generate_demos",
    "load_demos", "pitch_labels", "preprocess_images", "run_tool", "token_pitch", "tool_positions", "wd",
    # models
    "MODEL_CONFIGS", "REALTIME_TRAINED", "TINY", "TOOL_POSITION_SCALE_M", "ChunkPolicyField",
    "DeltaPolicyObs", "NoLookaheadDeltaPolicyObs", "POLICY_VARIANTS", "PolicyObs", "PresentPolicyObs",
    "ResidualWorldModelField", "ToolEmbed", "add_tool_position", "repeat_present", "build_models", "build_policy", "ensemble_policy",
    # training
    "PRESETS", "RESUME_KEYS", "autoencoder_pitch_loss", "check_resumable", "chunk_policy_loss", "drop_future",
    "load_checkpoint", "release_weights", "save_checkpoint", "train",
    # export
    "BASELINE_NOTES", "LOOKAHEAD_NOTES", "MAX_BUNDLE_BYTES", "PRESENT_NOTES", "POLICY_GRAPHS", "export_bundle",
]
