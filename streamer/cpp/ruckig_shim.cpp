// Allocation-free C ABI over ruckig::Ruckig<6> (velocity control interface).
//
// Compiled by build.rs together with the ruckig C++ sources that ship inside the crates.io
// package `ruckig` 0.19.4, WITHOUT the cloud client, and with the namespace renamed
// (-Druckig=awm_ruckig) so that these symbols can never collide with the official crate's own
// copy of the library (linked into the benchmark and tests as a dev-dependency).
//
// No heap allocation after `awm_ruckig_new`:
//  * DOFs = 6 is fixed, so every Vector is a std::array<double, 6>;
//  * without WITH_CLOUD_CLIENT, Trajectory's Container is std::array<T, 1> (checked below);
//  * InputParameter's std::vector / std::optional<std::vector> members stay empty and copying an
//    empty vector (Ruckig::update copies the input) does not allocate;
//  * throw_error = false: the validation never builds an error string.
// The test `tests/cxx_alloc.rs` proves it by interposing malloc & co. for the whole process.

#include <ruckig/ruckig.hpp>

#include <array>
#include <cmath>
#include <cstddef>
#include <new>
#include <type_traits>

#if defined(WITH_CLOUD_CLIENT)
#error "the streamer's ruckig must be built without the cloud client"
#endif

namespace {

constexpr std::size_t kDofs = 6;
using Otg = ruckig::Ruckig<kDofs>;
using Input = ruckig::InputParameter<kDofs>;
using Output = ruckig::OutputParameter<kDofs>;
using Traj = ruckig::Trajectory<kDofs>;

// The containers on the hot path are fixed-size arrays, not vectors.
static_assert(std::is_same_v<decltype(Input::current_velocity), std::array<double, kDofs>>);
static_assert(std::is_same_v<decltype(Output::new_velocity), std::array<double, kDofs>>);
static_assert(std::is_same_v<decltype(Traj{}.get_profiles()),
                             std::array<std::array<ruckig::Profile, kDofs>, 1>>,
              "Trajectory must use std::array storage (cloud client off)");

struct Shim {
    Otg otg;
    Input in;
    Output out;
    explicit Shim(double dt) : otg(dt) {}
};

}  // namespace

extern "C" {

// Creates the generator; `sync`: 0 = Time, 1 = TimeIfNecessary, 2 = Phase, 3 = None.
// Returns nullptr on invalid arguments or if the allocation fails.
void* awm_ruckig_new(double delta_time, const double* max_acc, const double* max_jerk,
                     int sync) noexcept {
    if (!(delta_time > 0.0) || max_acc == nullptr || max_jerk == nullptr) {
        return nullptr;
    }
    Shim* s = new (std::nothrow) Shim(delta_time);
    if (s == nullptr) {
        return nullptr;
    }
    s->in.control_interface = ruckig::ControlInterface::Velocity;
    switch (sync) {
        case 0: s->in.synchronization = ruckig::Synchronization::Time; break;
        case 1: s->in.synchronization = ruckig::Synchronization::TimeIfNecessary; break;
        case 2: s->in.synchronization = ruckig::Synchronization::Phase; break;
        default: s->in.synchronization = ruckig::Synchronization::None; break;
    }
    for (std::size_t i = 0; i < kDofs; ++i) {
        s->in.max_acceleration[i] = max_acc[i];
        s->in.max_jerk[i] = max_jerk[i];
        s->in.current_position[i] = 0.0;
        s->in.target_position[i] = 0.0;
        s->in.target_acceleration[i] = 0.0;
        // Ignored by the velocity interface; set finite for validation.
        s->in.max_velocity[i] = 1e9;
    }
    return s;
}

void awm_ruckig_free(void* h) noexcept { delete static_cast<Shim*>(h); }

// One control cycle: from the current velocity/acceleration to the target velocity (target
// acceleration zero). Writes the state one delta_time later. Returns ruckig::Result
// (0 Working, 1 Finished, < 0 error); on error the outputs are left untouched.
int awm_ruckig_update(void* h, const double* cur_vel, const double* cur_acc,
                      const double* target_vel, double* new_vel, double* new_acc) noexcept {
    Shim* s = static_cast<Shim*>(h);
    try {
        for (std::size_t i = 0; i < kDofs; ++i) {
            s->in.current_velocity[i] = cur_vel[i];
            s->in.current_acceleration[i] = cur_acc[i];
            s->in.target_velocity[i] = target_vel[i];
        }
        const ruckig::Result r = s->otg.update(s->in, s->out);
        if (static_cast<int>(r) < 0) {
            return static_cast<int>(r);
        }
        for (std::size_t i = 0; i < kDofs; ++i) {
            new_vel[i] = s->out.new_velocity[i];
            new_acc[i] = s->out.new_acceleration[i];
        }
        // Keep the (ignored) position bounded so that long runs never overflow it.
        s->in.current_position = s->out.new_position;
        for (std::size_t i = 0; i < kDofs; ++i) {
            if (!std::isfinite(s->in.current_position[i]) || std::fabs(s->in.current_position[i]) > 1e6) {
                s->in.current_position[i] = 0.0;
            }
        }
        return static_cast<int>(r);
    } catch (...) {
        return -1;
    }
}

// Forces a recalculation on the next update.
void awm_ruckig_reset(void* h) noexcept { static_cast<Shim*>(h)->otg.reset(); }

// Positive control for the allocation test: one operator new + delete inside this library.
int awm_ruckig_probe_new() noexcept {
    int* p = new (std::nothrow) int(42);
    const int v = (p != nullptr) ? *p : 0;
    delete p;
    return v;
}

}  // extern "C"
