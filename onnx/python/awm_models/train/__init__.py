"""Training the three models from a dataset recorded by `awm record` (issue 23), with no
privileged labels: `python -m awm_models.train --dataset DIR --out BUNDLE` (onnx/README.md,
"Training from recordings").

One concern a module:

* `dataset` — reading and checking the recorded dataset (LeRobot v3.0 frames, one WAV per
  episode); a bad one is a `DatasetError` naming the file and field;
* `episodes` — a recorded episode as the daemon sees it per frame (features through `awm fbank`
  with the recordings' own calibration, windows, action chunks, frame condition);
* `distributed` — one process or several under `torchrun` (DDP, gloo on CPU, nccl on CUDA) and
  the micro-batches that make the result independent of the process count;
* `stages` — the autoencoder, world model and policy stages (the water trainer's models, losses
  and helpers);
* `cli` — the command line; the bundle is written by the water trainer's `export_bundle`.
"""

from .dataset import DatasetError, RecordedDataset, load

__all__ = ["DatasetError", "RecordedDataset", "load"]
