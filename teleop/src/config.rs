//! One configuration table for any of the devices, and the device it opens.

use std::fs::File;

use awm_core::Timestamp;
use serde::{Deserialize, Serialize};

use crate::evdev::{Gamepad, GamepadConfig};
use crate::keyboard::{Keyboard, KeyboardConfig};
use crate::spacenav::{SpaceNav, SpaceNavConfig};
use crate::{Buttons, ConfigError, Device, DeviceError, Inputs, Mapping, Teleop};

/// Which device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeviceKind {
    /// A SpaceMouse through spacenavd.
    Spacenav,
    /// An evdev gamepad.
    Gamepad,
    /// The controlling terminal's keyboard.
    Keyboard,
}

/// `[teleop]`: the device, its settings and the mapping (each device's
/// `default_mapping()` when absent).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TeleopConfig {
    /// Which device to open.
    pub device: DeviceKind,
    /// spacenavd settings (defaults when absent).
    #[serde(default)]
    pub spacenav: Option<SpaceNavConfig>,
    /// Gamepad settings (required for `device = "gamepad"`: the path).
    #[serde(default)]
    pub gamepad: Option<GamepadConfig>,
    /// Key map (defaults when absent).
    #[serde(default)]
    pub keyboard: Option<KeyboardConfig>,
    /// The mapping.
    #[serde(default)]
    pub mapping: Option<Mapping>,
}

/// Opening the configured device failed.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// The configuration is unusable.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The device could not be opened.
    #[error(transparent)]
    Device(#[from] DeviceError),
}

impl TeleopConfig {
    /// The mapping in effect.
    pub fn mapping(&self) -> Mapping {
        self.mapping.clone().unwrap_or_else(|| match self.device {
            DeviceKind::Spacenav => crate::spacenav::default_mapping(),
            DeviceKind::Gamepad => crate::evdev::default_mapping(),
            DeviceKind::Keyboard => crate::keyboard::default_mapping(),
        })
    }

    /// Checks the device's settings and the mapping, without opening anything.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.mapping().validate()?;
        match self.device {
            DeviceKind::Spacenav => {
                if let Some(s) = &self.spacenav
                    && !(s.full_scale.is_finite() && s.full_scale > 0.0)
                {
                    return Err(ConfigError::Invalid {
                        field: "teleop.spacenav.full_scale".into(),
                        why: format!("{} is not a positive number", s.full_scale),
                    });
                }
            }
            DeviceKind::Gamepad => match &self.gamepad {
                Some(g) => g.validate()?,
                None => {
                    return Err(ConfigError::Invalid {
                        field: "teleop.gamepad".into(),
                        why: "device = \"gamepad\" needs [teleop.gamepad] with its path".into(),
                    });
                }
            },
            DeviceKind::Keyboard => self.keyboard.clone().unwrap_or_default().validate()?,
        }
        Ok(())
    }

    /// Opens the device and wraps it with the mapping.
    pub fn open(&self) -> Result<Teleop<AnyDevice>, OpenError> {
        self.validate()?;
        let dev = match self.device {
            DeviceKind::Spacenav => {
                let cfg = self.spacenav.clone().unwrap_or_default();
                AnyDevice::SpaceNav(Box::new(SpaceNav::connect(&cfg)?))
            }
            DeviceKind::Gamepad => {
                // validate() checked it is there.
                let g = self.gamepad.as_ref().ok_or_else(|| ConfigError::Invalid {
                    field: "teleop.gamepad".into(),
                    why: "missing".into(),
                })?;
                AnyDevice::Gamepad(Box::new(Gamepad::open(g)?))
            }
            DeviceKind::Keyboard => {
                let cfg = self.keyboard.clone().unwrap_or_default();
                AnyDevice::Keyboard(Box::new(Keyboard::open_tty(&cfg)?))
            }
        };
        Ok(Teleop::new(dev, self.mapping())?)
    }
}

/// Whichever device the configuration named.
#[derive(Debug)]
pub enum AnyDevice {
    /// spacenavd.
    SpaceNav(Box<SpaceNav>),
    /// An evdev node.
    Gamepad(Box<Gamepad<File>>),
    /// The terminal.
    Keyboard(Box<Keyboard<File>>),
}

impl Device for AnyDevice {
    fn poll(&mut self, now: Timestamp) -> Result<bool, DeviceError> {
        match self {
            Self::SpaceNav(d) => d.poll(now),
            Self::Gamepad(d) => d.poll(now),
            Self::Keyboard(d) => d.poll(now),
        }
    }

    fn inputs(&self) -> &Inputs {
        match self {
            Self::SpaceNav(d) => d.inputs(),
            Self::Gamepad(d) => d.inputs(),
            Self::Keyboard(d) => d.inputs(),
        }
    }

    fn take_presses(&mut self) -> Buttons {
        match self {
            Self::SpaceNav(d) => d.take_presses(),
            Self::Gamepad(d) => d.take_presses(),
            Self::Keyboard(d) => d.take_presses(),
        }
    }

    fn describe(&self) -> &str {
        match self {
            Self::SpaceNav(d) => d.describe(),
            Self::Gamepad(d) => d.describe(),
            Self::Keyboard(d) => d.describe(),
        }
    }
}
