"""awm_view: the live and recorded view of awm in Rerun (issue 23, "A live view").

* `python -m awm_view DIR [--episode N] [--replay REPLAY_DIR]` — a recorded episode (`awm record`,
  record/README.md) on one timeline: the spectrogram heard (the episode's WAV through `awm fbank`,
  the daemon's own front end), the world model's predicted future from an `awm replay --record`
  folder, the camera frames, the commands and the arm state, the episode's task and label.
* `python -m awm_view --live` — a running daemon's services (awm/telemetry, twist_cmd, arm_state,
  audio, camera, teleop) as they come, through a read-only iceoryx2 subscriber.

Both save a .rrd (`--save`, the default), spawn the Rerun viewer only with `--spawn`, and can render
a static PNG with matplotlib (`--png`) from the data the recording holds. See view/README.md.
"""

from .recorded import ViewError

__all__ = ["ViewError"]
