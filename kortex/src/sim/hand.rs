//! The scripted "hand" of the simulator's admittance mode ([`HandScript`], `--hand FILE`): the
//! base-frame tool twist a person's hand would impose while the arm is in CARTESIAN admittance.
//!
//! # File format
//!
//! Plain text, one row per line: `t_s, vx, vy, vz, wx, wy, wz` — the time in seconds since the
//! arm **entered** admittance, then the tool twist in the **base** frame in m/s and **rad/s**.
//! Fields are separated by commas and/or white space; `#` starts a comment; blank lines are
//! ignored. Times must be finite, ≥ 0 and strictly increasing; every value must be finite.
//!
//! The twist is piecewise constant: a row's twist holds from its time until the next row's;
//! before the first row the hand is still, and the **last row's twist holds for ever**, so a
//! script that lets go ends with a zero row. Example (push 2 cm/s along +x for a second, then
//! turn 0.1 rad/s about z for half a second, then let go):
//!
//! ```text
//! # t_s  vx    vy  vz  wx  wy  wz
//! 0.0    0.02  0   0   0   0   0
//! 1.0    0     0   0   0   0   0.1
//! 1.5    0     0   0   0   0   0
//! ```
//!
//! The simulator integrates the twist like a twist command in the base frame, saturated to the
//! same Cartesian soft limits.

use std::path::{Path, PathBuf};

use awm_core::Twist;

/// A hand trajectory: `(t_s, twist)` rows, strictly increasing in time. See the module docs.
#[derive(Debug, Clone, PartialEq)]
pub struct HandScript {
    rows: Vec<(f64, Twist)>,
}

/// A hand file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum HandError {
    /// The file could not be read.
    #[error("hand file {path}: cannot read: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A line is not a valid row.
    #[error("hand file {path}, line {line}: {why}")]
    Row {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        why: String,
    },
}

impl HandScript {
    /// Rows `(t_s, base-frame twist)`; times finite, ≥ 0 and strictly increasing.
    pub fn new(rows: Vec<(f64, Twist)>) -> Result<Self, String> {
        let mut last = None;
        for (i, (t, tw)) in rows.iter().enumerate() {
            if !t.is_finite() || *t < 0.0 {
                return Err(format!("row {}: time {t} must be finite and >= 0", i + 1));
            }
            if last.is_some_and(|l| *t <= l) {
                return Err(format!(
                    "row {}: time {t} is not after the previous row's",
                    i + 1
                ));
            }
            if !tw.is_finite() {
                return Err(format!("row {}: non-finite twist {tw:?}", i + 1));
            }
            last = Some(*t);
        }
        Ok(Self { rows })
    }

    /// Parses the text of a hand file; `path` is named in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, HandError> {
        let err = |line: usize, why: String| HandError::Row {
            path: path.to_path_buf(),
            line,
            why,
        };
        let mut rows = Vec::new();
        let mut last: Option<f64> = None;
        for (i, raw) in text.lines().enumerate() {
            let line = i + 1;
            let body = raw.split('#').next().unwrap_or("");
            let fields: Vec<&str> = body
                .split(|c: char| c == ',' || c.is_whitespace())
                .filter(|f| !f.is_empty())
                .collect();
            if fields.is_empty() {
                continue;
            }
            if fields.len() != 7 {
                return Err(err(
                    line,
                    format!(
                        "{} fields, expected 7 (t_s, vx, vy, vz, wx, wy, wz)",
                        fields.len()
                    ),
                ));
            }
            let mut v = [0.0f64; 7];
            for (k, f) in fields.iter().enumerate() {
                v[k] = f
                    .parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| err(line, format!("{f:?} is not a finite number")))?;
            }
            if v[0] < 0.0 {
                return Err(err(line, format!("time {} s is negative", v[0])));
            }
            if let Some(l) = last
                && v[0] <= l
            {
                return Err(err(
                    line,
                    format!("time {} s is not after the previous row's {l} s", v[0]),
                ));
            }
            last = Some(v[0]);
            rows.push((
                v[0],
                Twist {
                    linear: [v[1], v[2], v[3]],
                    angular: [v[4], v[5], v[6]],
                },
            ));
        }
        Ok(Self { rows })
    }

    /// Reads and parses a hand file.
    pub fn load(path: &Path) -> Result<Self, HandError> {
        let text = std::fs::read_to_string(path).map_err(|source| HandError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// The rows.
    pub fn rows(&self) -> &[(f64, Twist)] {
        &self.rows
    }

    /// The hand's base-frame twist `t` seconds after entering admittance.
    pub fn twist_at(&self, t: f64) -> Twist {
        match self.rows.iter().rposition(|(t0, _)| *t0 <= t) {
            Some(i) => self.rows[i].1,
            None => Twist::ZERO,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_rows_comments_and_separators_and_holds_the_last_row() {
        let h = HandScript::parse(
            "# t vx vy vz wx wy wz\n\n0.5, 0.02,0,0, 0,0,0\n1.0 0 0 0 0 0 0.1 # turn\n2 0 0 0 0 0 0\n",
            Path::new("h.txt"),
        )
        .unwrap();
        assert_eq!(h.rows().len(), 3);
        assert_eq!(h.twist_at(0.0), Twist::ZERO);
        assert_eq!(h.twist_at(0.5).linear, [0.02, 0.0, 0.0]);
        assert_eq!(h.twist_at(0.99).linear, [0.02, 0.0, 0.0]);
        assert_eq!(h.twist_at(1.0).angular, [0.0, 0.0, 0.1]);
        assert_eq!(h.twist_at(100.0), Twist::ZERO);
    }

    #[test]
    fn bad_rows_name_the_file_and_line() {
        for (text, want) in [
            ("0 1 2\n", "line 1: 3 fields"),
            (
                "0 0 0 0 0 0 0\n0 0 0 0 0 0 0\n",
                "line 2: time 0 s is not after",
            ),
            ("-1 0 0 0 0 0 0\n", "negative"),
            ("0 x 0 0 0 0 0\n", "\"x\" is not a finite number"),
            ("0 NaN 0 0 0 0 0\n", "not a finite number"),
        ] {
            let e = HandScript::parse(text, Path::new("hand.csv")).unwrap_err();
            let msg = e.to_string();
            assert!(msg.starts_with("hand file hand.csv, line"), "{msg}");
            assert!(msg.contains(want), "{msg} lacks {want}");
        }
    }
}
