//! Safe wrappers over `cpp/knf_shim.cc`: kaldi-native-fbank from the PyPI wheel, configured as the
//! paper's front end (44.1 kHz, 25/10 ms, 128 mel bins, 20 Hz..Nyquist, hanning, dither 0, DC
//! removal, pre-emphasis 0.97, snip_edges, no energy, FFT 2048). Input is float in [-1, 1], as
//! awm's: knf does not scale by 32768 (checked against awm on the golden chirp before timing).

use std::ffi::c_void;

unsafe extern "C" {
    fn awm_knf_online_new(sample_rate: f32, n_mels: i32) -> *mut c_void;
    fn awm_knf_online_free(p: *mut c_void);
    fn awm_knf_online_accept(p: *mut c_void, sample_rate: f32, x: *const f32, n: i32) -> i32;
    fn awm_knf_online_frame(p: *mut c_void, i: i32, out: *mut f32) -> i32;
    fn awm_knf_online_pop(p: *mut c_void, n: i32);
    fn awm_knf_online_dim(p: *mut c_void) -> i32;
    fn awm_knf_offline_new(sample_rate: f32, n_mels: i32) -> *mut c_void;
    fn awm_knf_offline_free(p: *mut c_void);
    fn awm_knf_offline_sizes(p: *mut c_void, len: *mut i32, shift: *mut i32, padded: *mut i32);
    fn awm_knf_offline_compute(
        p: *mut c_void,
        x: *const f32,
        n: i32,
        out: *mut f32,
        max_frames: i32,
    ) -> i32;
}

/// The wheel's version, as its Python package reported at build time.
pub const VERSION: &str = env!("AWM_KNF_VERSION");
/// The wheel's package folder at build time.
pub const DIR: &str = env!("AWM_KNF_DIR_BUILT");

/// `knf::OnlineFbank`, the streaming extractor.
#[derive(Debug)]
pub struct OnlineFbank {
    p: *mut c_void,
    rate: f32,
    dim: usize,
    /// Frames taken out so far (knf numbers frames from the start, popped ones included).
    next: i32,
    popped: i32,
}

impl OnlineFbank {
    /// A fresh extractor at `sample_rate` with `n_mels` bins.
    pub fn new(sample_rate: f32, n_mels: usize) -> Option<Self> {
        // SAFETY: plain C call; null on failure.
        let p = unsafe { awm_knf_online_new(sample_rate, n_mels as i32) };
        if p.is_null() {
            return None;
        }
        // SAFETY: p is a live extractor.
        let dim = unsafe { awm_knf_online_dim(p) } as usize;
        Some(Self {
            p,
            rate: sample_rate,
            dim,
            next: 0,
            popped: 0,
        })
    }

    /// Feature dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// `AcceptWaveform`, then copies each newly ready frame into `out` (`dim` floats) and calls
    /// `emit` with it; returns the number of new frames. Frames stay in knf's buffer until
    /// [`OnlineFbank::pop_taken`].
    pub fn accept(&mut self, x: &[f32], out: &mut [f32], mut emit: impl FnMut(&[f32])) -> usize {
        assert!(out.len() >= self.dim);
        // SAFETY: x is valid for x.len() floats; p is live.
        let ready = unsafe { awm_knf_online_accept(self.p, self.rate, x.as_ptr(), x.len() as i32) };
        let mut n = 0;
        while self.next < ready {
            // SAFETY: out holds dim floats; the index is ready.
            let rc = unsafe { awm_knf_online_frame(self.p, self.next, out.as_mut_ptr()) };
            debug_assert_eq!(rc, 0);
            emit(&out[..self.dim]);
            self.next += 1;
            n += 1;
        }
        n
    }

    /// Discards the frames already taken (keeps memory flat over long runs).
    pub fn pop_taken(&mut self) {
        let n = self.next - self.popped;
        if n > 0 {
            // SAFETY: p is live; n frames exist and were taken.
            unsafe { awm_knf_online_pop(self.p, n) };
            self.popped = self.next;
        }
    }
}

impl Drop for OnlineFbank {
    fn drop(&mut self) {
        // SAFETY: p came from awm_knf_online_new and is freed once.
        unsafe { awm_knf_online_free(self.p) }
    }
}

/// knf's frame computer over a whole signal (`knf::ExtractWindow` + `knf::FbankComputer::Compute`
/// per frame, the loop of `OnlineFbank::ComputeFeatures` without the streaming buffer).
#[derive(Debug)]
pub struct OfflineFbank {
    p: *mut c_void,
    dim: usize,
}

impl OfflineFbank {
    /// A computer at `sample_rate` with `n_mels` bins.
    pub fn new(sample_rate: f32, n_mels: usize) -> Option<Self> {
        // SAFETY: plain C call; null on failure.
        let p = unsafe { awm_knf_offline_new(sample_rate, n_mels as i32) };
        (!p.is_null()).then_some(Self { p, dim: n_mels })
    }

    /// `(frame length, frame shift, padded FFT length)` in samples as knf derives them.
    pub fn sizes(&self) -> (usize, usize, usize) {
        let (mut a, mut b, mut c) = (0, 0, 0);
        // SAFETY: p is live; the out-pointers are valid.
        unsafe { awm_knf_offline_sizes(self.p, &mut a, &mut b, &mut c) };
        (a as usize, b as usize, c as usize)
    }

    /// All frames of `x` into `out` (`frames × dim`, as many as fit); returns the frame count.
    pub fn compute(&mut self, x: &[f32], out: &mut [f32]) -> usize {
        let max = (out.len() / self.dim) as i32;
        // SAFETY: x and out are valid for their lengths; the shim writes at most max frames.
        unsafe {
            awm_knf_offline_compute(self.p, x.as_ptr(), x.len() as i32, out.as_mut_ptr(), max)
                as usize
        }
    }
}

impl Drop for OfflineFbank {
    fn drop(&mut self) {
        // SAFETY: p came from awm_knf_offline_new and is freed once.
        unsafe { awm_knf_offline_free(self.p) }
    }
}
