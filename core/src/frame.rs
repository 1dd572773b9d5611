//! The frame a twist, a pose or a policy's actions are expressed in — one definition for the
//! daemon's config (`"tool"` / `"base"`), the arm calibration, the command streamer and the wire
//! (`awm_ipc::TwistCommand::frame`: `Tool` = 1, `Base` = 2). The Kortex protocol's own
//! `CARTESIAN_REFERENCE_FRAME` codes stay with the Kortex client (kortex/src/units.rs).

/// The tool (end-effector) frame or the robot base frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
#[repr(u32)]
pub enum Frame {
    /// The tool (end-effector) frame.
    Tool = 1,
    /// The robot base frame.
    Base = 2,
}

impl Frame {
    /// Every variant.
    pub const ALL: &'static [Frame] = &[Frame::Tool, Frame::Base];

    /// The variant with the wire value `v` (`Tool` = 1, `Base` = 2).
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            1 => Some(Frame::Tool),
            2 => Some(Frame::Base),
            _ => None,
        }
    }

    /// The name as in the configuration files.
    pub fn name(self) -> &'static str {
        match self {
            Frame::Tool => "tool",
            Frame::Base => "base",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_values_and_names_round_trip() {
        for f in Frame::ALL {
            assert_eq!(Frame::from_u32(*f as u32), Some(*f));
        }
        assert_eq!((Frame::Tool as u32, Frame::Base as u32), (1, 2));
        assert_eq!(Frame::from_u32(0), None);
        assert_eq!(Frame::from_u32(3), None);
        assert_eq!((Frame::Tool.name(), Frame::Base.name()), ("tool", "base"));
    }
}
