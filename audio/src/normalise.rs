//! Linear normalisation of log-Mel frames to [-1, 1]: `y = 2 (x - min) / (max - min) - 1`, with the
//! training set's min and max (from the calibration file, see `awm-calib`).

use crate::AudioError;

/// The paper's min/max normalisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normaliser {
    min: f32,
    scale: f32,
    clip: bool,
}

impl Normaliser {
    /// From the training set's global `min` and `max` log energies. With `clip`, values outside the
    /// training range are clamped to [-1, 1] (live audio can be louder or quieter than any
    /// training clip; the models never saw values outside the range).
    pub fn min_max(min: f32, max: f32, clip: bool) -> Result<Self, AudioError> {
        if !(min.is_finite() && max.is_finite() && max > min) {
            return Err(AudioError::Calibration {
                what: "normalisation".into(),
                why: format!("min {min} / max {max}: need finite values with max > min"),
            });
        }
        Ok(Self {
            min,
            scale: 2.0 / (max - min),
            clip,
        })
    }

    /// Normalises a frame in place.
    pub fn apply(&self, frame: &mut [f32]) {
        for x in frame {
            let y = (*x - self.min) * self.scale - 1.0;
            *x = if self.clip { y.clamp(-1.0, 1.0) } else { y };
        }
    }

    /// The inverse map, for turning a predicted spectrogram back into log energies.
    pub fn invert(&self, frame: &mut [f32]) {
        for x in frame {
            *x = (*x + 1.0) / self.scale + self.min;
        }
    }
}
