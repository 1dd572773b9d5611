// A C ABI over kaldi-native-fbank (the PyPI wheel's headers and library), the anchor of the
// awm-bench fbank benchmark. Compiled by bench/build.rs with -D_GLIBCXX_USE_CXX11_ABI=0, the ABI
// the wheel was built with (its option structs hold std::string).
#include <algorithm>
#include <cstdint>
#include <cstring>
#include <new>
#include <vector>

#include "kaldi-native-fbank/csrc/feature-fbank.h"
#include "kaldi-native-fbank/csrc/feature-window.h"
#include "kaldi-native-fbank/csrc/online-feature.h"

namespace {

// The paper's front end (see audio/tests/golden/README.md), in knf's option names.
knf::FbankOptions awm_options(float sample_rate, int32_t n_mels) {
  knf::FbankOptions o;
  o.frame_opts.samp_freq = sample_rate;
  o.frame_opts.frame_length_ms = 25.0f;
  o.frame_opts.frame_shift_ms = 10.0f;
  o.frame_opts.dither = 0.0f;  // knf's default is 3e-5 (random): must be off
  o.frame_opts.preemph_coeff = 0.97f;
  o.frame_opts.remove_dc_offset = true;
  o.frame_opts.window_type = "hanning";  // knf's default is "povey"
  o.frame_opts.round_to_power_of_two = true;
  o.frame_opts.snip_edges = true;
  o.mel_opts.num_bins = n_mels;
  o.mel_opts.low_freq = 20.0f;
  o.mel_opts.high_freq = 0.0f;
  o.use_energy = false;
  o.use_log_fbank = true;
  o.use_power = true;
  return o;
}

// Offline state: the frame computer and window function, reused across whole-window calls.
struct Offline {
  knf::FbankOptions opts;
  knf::FbankComputer computer;
  knf::FeatureWindowFunction window_fn;
  std::vector<float> wave;
  std::vector<float> frame;
  explicit Offline(const knf::FbankOptions &o)
      : opts(o), computer(o), window_fn(o.frame_opts) {}
};

}  // namespace

extern "C" {

// ---- streaming: knf::OnlineFbank ----

void *awm_knf_online_new(float sample_rate, int32_t n_mels) {
  try {
    return new knf::OnlineFbank(awm_options(sample_rate, n_mels));
  } catch (...) {
    return nullptr;
  }
}

void awm_knf_online_free(void *p) { delete static_cast<knf::OnlineFbank *>(p); }

// AcceptWaveform(n samples); returns the number of frames ready (counting popped ones).
int32_t awm_knf_online_accept(void *p, float sample_rate, const float *x, int32_t n) {
  auto *f = static_cast<knf::OnlineFbank *>(p);
  f->AcceptWaveform(sample_rate, x, n);
  return f->NumFramesReady();
}

// Copies frame `i` (dim floats) to `out`; returns 0, or -1 when `i` is not ready.
int32_t awm_knf_online_frame(void *p, int32_t i, float *out) {
  auto *f = static_cast<knf::OnlineFbank *>(p);
  if (i < 0 || i >= f->NumFramesReady()) return -1;
  std::memcpy(out, f->GetFrame(i), sizeof(float) * f->Dim());
  return 0;
}

// Discards the oldest n frames (keeps memory flat in long runs).
void awm_knf_online_pop(void *p, int32_t n) { static_cast<knf::OnlineFbank *>(p)->Pop(n); }

int32_t awm_knf_online_dim(void *p) { return static_cast<knf::OnlineFbank *>(p)->Dim(); }

// ---- offline: FbankComputer over a whole signal, as knf's OnlineFbank does per frame ----

void *awm_knf_offline_new(float sample_rate, int32_t n_mels) {
  try {
    return new Offline(awm_options(sample_rate, n_mels));
  } catch (...) {
    return nullptr;
  }
}

void awm_knf_offline_free(void *p) { delete static_cast<Offline *>(p); }

// Window length and shift in samples as knf computes them from the options (float arithmetic).
void awm_knf_offline_sizes(void *p, int32_t *len, int32_t *shift, int32_t *padded) {
  auto *o = static_cast<Offline *>(p);
  *len = o->opts.frame_opts.WindowSize();
  *shift = o->opts.frame_opts.WindowShift();
  *padded = o->opts.frame_opts.PaddedWindowSize();
}

// Computes every frame of x[0..n) (snip_edges) into out (frames x dim floats, at most max_frames
// frames); returns the number of frames written.
int32_t awm_knf_offline_compute(void *p, const float *x, int32_t n, float *out, int32_t max_frames) {
  auto *o = static_cast<Offline *>(p);
  o->wave.assign(x, x + n);
  int32_t frames = knf::NumFrames(n, o->opts.frame_opts, true);
  if (frames > max_frames) frames = max_frames;
  int32_t dim = o->computer.Dim();
  for (int32_t f = 0; f < frames; ++f) {
    // As OnlineGenericBaseFeature::ComputeFeatures: ExtractWindow does not clear the zero padding,
    // and Compute transforms the buffer in place, so it must be cleared per frame.
    std::fill(o->frame.begin(), o->frame.end(), 0.0f);
    knf::ExtractWindow(0, o->wave, f, o->opts.frame_opts, o->window_fn, &o->frame, nullptr);
    o->computer.Compute(0.0f, 1.0f, &o->frame, out + static_cast<int64_t>(f) * dim);
  }
  return frames;
}

}  // extern "C"
