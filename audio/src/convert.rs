//! Sample format conversion: interleaved device or file samples → mono `f32` in [-1, 1] of one
//! chosen channel, as an iterator the ring consumes directly (no intermediate buffer).

/// A sample type that converts to `f32` full scale [-1, 1).
pub trait IntoF32: Copy {
    /// The value scaled to [-1, 1).
    fn into_f32(self) -> f32;
}

impl IntoF32 for f32 {
    fn into_f32(self) -> f32 {
        self
    }
}

impl IntoF32 for i16 {
    fn into_f32(self) -> f32 {
        self as f32 / 32_768.0
    }
}

impl IntoF32 for i32 {
    fn into_f32(self) -> f32 {
        (self as f64 / 2_147_483_648.0) as f32
    }
}

impl IntoF32 for u8 {
    fn into_f32(self) -> f32 {
        (self as f32 - 128.0) / 128.0
    }
}

/// A 24-bit sample held in the low bits of an `i32` (sign-extended), as cpal and WAV decoders give it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct I24(pub i32);

impl IntoF32 for I24 {
    fn into_f32(self) -> f32 {
        self.0 as f32 / 8_388_608.0
    }
}

/// The samples of `channel` in an interleaved buffer of `channels` channels, as `f32`.
/// A trailing partial frame is ignored. `channel` must be `< channels` (checked when a source is
/// configured, so the callback never has to).
pub fn channel_samples<T: IntoF32>(
    data: &[T],
    channels: usize,
    channel: usize,
) -> impl ExactSizeIterator<Item = f32> + '_ {
    let channels = channels.max(1);
    let channel = channel.min(channels - 1);
    data.chunks_exact(channels)
        .map(move |frame| frame[channel].into_f32())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_scale_of_each_format() {
        assert_eq!(i16::MIN.into_f32(), -1.0);
        assert_eq!(16_384i16.into_f32(), 0.5);
        assert_eq!(i32::MIN.into_f32(), -1.0);
        assert_eq!((1i32 << 30).into_f32(), 0.5);
        assert_eq!(I24(-(1 << 23)).into_f32(), -1.0);
        assert_eq!(I24(1 << 22).into_f32(), 0.5);
        assert_eq!(0u8.into_f32(), -1.0);
        assert_eq!(192u8.into_f32(), 0.5);
        assert_eq!(0.25f32.into_f32(), 0.25);
    }

    #[test]
    fn picks_the_configured_channel() {
        let data: Vec<i16> = vec![1, 2, 3, 10, 20, 30, 100, 200];
        let ch1: Vec<f32> = channel_samples(&data, 3, 1).collect();
        assert_eq!(ch1, vec![2.0 / 32768.0, 20.0 / 32768.0]);
        assert_eq!(channel_samples(&data, 3, 2).len(), 2);
        let mono: Vec<f32> = channel_samples(&data[..3], 1, 0).collect();
        assert_eq!(mono.len(), 3);
    }
}
