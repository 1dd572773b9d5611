//! cpal (ALSA) capture devices. (Filled in by the device work.)
