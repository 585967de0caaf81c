//! The `core` of a scene: the homogeneous half-space below the shell.
//!
//! JSON forms (one of):
//! - `"absorber"`: a perfect absorber (the `f_shell` switch: light that leaves
//!   the shell through its bottom plane never comes back);
//! - `{"measured": "marble", "g": 0.0}`: a material of the measured table
//!   (PHYSICS.md; Jensen et al. 2001; [`crate::volume::presets::MEASURED`]), whose reduced `sigma_s'` becomes
//!   `sigma_s = sigma_s' / (1 - g)` for a Henyey-Greenstein `g`;
//! - `{"sigma_s": [r, g, b], "sigma_a": [r, g, b], "g": 0.0}`: explicit
//!   coefficients, 1/mm.

use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize};

use crate::Rgb;
use crate::volume::presets::{MEASURED, measured};

/// A homogeneous medium: the core half-space below the shell. Coefficients in 1/mm.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HomogeneousCore {
    /// Scattering coefficient per channel, 1/mm (not reduced).
    pub sigma_s: Rgb,
    /// Absorption coefficient per channel, 1/mm.
    pub sigma_a: Rgb,
    /// Henyey-Greenstein asymmetry, in (-1, 1) (default 0 in a document).
    #[serde(default)]
    pub g: f32,
}

impl HomogeneousCore {
    /// Extinction coefficient `sigma_s + sigma_a` per channel, 1/mm.
    pub fn sigma_t(&self) -> [f64; 3] {
        std::array::from_fn(|c| self.sigma_s[c] as f64 + self.sigma_a[c] as f64)
    }

    /// A material of the measured table (PHYSICS.md) with Henyey-Greenstein
    /// `g`: the table's reduced `sigma_s'` becomes `sigma_s = sigma_s' / (1 - g)`.
    /// `None` for an unknown name; `g` is not checked here.
    pub fn measured(name: &str, g: f32) -> Option<HomogeneousCore> {
        let row = measured(name)?;
        let s = 1.0 / (1.0 - g);
        Some(HomogeneousCore { sigma_s: row.sigma_s_prime.map(|v| v * s), sigma_a: row.sigma_a, g })
    }

    /// Single-scattering albedo per channel (0 where `sigma_t` is 0).
    pub fn albedo(&self) -> [f64; 3] {
        let t = self.sigma_t();
        std::array::from_fn(|c| if t[c] > 0.0 { self.sigma_s[c] as f64 / t[c] } else { 0.0 })
    }
}

/// Names of the measured materials, for error messages.
pub fn measured_names() -> Vec<&'static str> {
    MEASURED.iter().map(|m| m.name).collect()
}

/// The scene's `core` entry, as written in the document.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(untagged)]
pub enum CoreSpec {
    /// `"absorber"`: a perfect absorber below the shell (the `f_shell` switch).
    Absorber(AbsorberTag),
    /// A measured material: `{"measured": "marble", "g": 0.0}`.
    Measured(MeasuredCore),
    /// Explicit coefficients: `{"sigma_s": [...], "sigma_a": [...], "g": 0.0}`.
    Coefficients(HomogeneousCore),
}

/// The string `"absorber"`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AbsorberTag {
    /// The only value.
    Absorber,
}

/// A core made of a measured material.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeasuredCore {
    /// Name in the measured table (PHYSICS.md), e.g. `"marble"`.
    pub measured: String,
    /// Henyey-Greenstein asymmetry (default 0); `sigma_s = sigma_s' / (1 - g)`.
    #[serde(default)]
    pub g: f32,
}

impl<'de> Deserialize<'de> for CoreSpec {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        // Dispatch on the shape by hand: an untagged derive would only say
        // "did not match any variant".
        let v = serde_json::Value::deserialize(d)?;
        match &v {
            serde_json::Value::String(s) if s == "absorber" => Ok(CoreSpec::Absorber(AbsorberTag::Absorber)),
            serde_json::Value::Object(m) if m.contains_key("measured") => {
                serde_json::from_value(v).map(CoreSpec::Measured).map_err(D::Error::custom)
            }
            serde_json::Value::Object(m) if m.contains_key("sigma_s") || m.contains_key("sigma_a") => {
                serde_json::from_value(v).map(CoreSpec::Coefficients).map_err(D::Error::custom)
            }
            _ => Err(D::Error::custom(
                "expected \"absorber\", {\"measured\": name, \"g\": g} or {\"sigma_s\": [r, g, b], \"sigma_a\": [r, g, b], \"g\": g}",
            )),
        }
    }
}

impl CoreSpec {
    /// The core's medium, or `None` for the perfect absorber. Errors are
    /// `(field path below "core", message)`.
    pub fn resolve(&self) -> Result<Option<HomogeneousCore>, (String, String)> {
        let check_g = |g: f32| {
            if g.is_finite() && g.abs() < 1.0 {
                Ok(())
            } else {
                Err(("g".to_string(), format!("must be finite with |g| < 1, got {g}")))
            }
        };
        match self {
            CoreSpec::Absorber(_) => Ok(None),
            CoreSpec::Measured(m) => {
                check_g(m.g)?;
                HomogeneousCore::measured(&m.measured, m.g).map(Some).ok_or_else(|| {
                    (
                        "measured".to_string(),
                        format!("unknown material {:?}; known: {}", m.measured, measured_names().join(", ")),
                    )
                })
            }
            CoreSpec::Coefficients(c) => {
                check_g(c.g)?;
                for (name, v) in [("sigma_s", c.sigma_s), ("sigma_a", c.sigma_a)] {
                    for (ch, x) in v.iter().enumerate() {
                        if !x.is_finite() || *x < 0.0 || *x > crate::volume::MAX_SIGMA_T {
                            return Err((
                                format!("{name}[{ch}]"),
                                format!("must be finite, >= 0 and <= 1e6 /mm, got {x}"),
                            ));
                        }
                    }
                }
                Ok(Some(*c))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn three_forms_parse_and_resolve() {
        let a: CoreSpec = serde_json::from_str("\"absorber\"").unwrap();
        assert_eq!(a.resolve().unwrap(), None);
        let m: CoreSpec = serde_json::from_str(r#"{"measured": "marble", "g": 0.5}"#).unwrap();
        let c = m.resolve().unwrap().unwrap();
        assert!((c.sigma_s[0] - 4.38).abs() < 1e-5 && c.sigma_a[2] == 0.0071 && c.g == 0.5);
        let e: CoreSpec = serde_json::from_str(r#"{"sigma_s": [1, 2, 3], "sigma_a": [0, 0, 1]}"#).unwrap();
        let c = e.resolve().unwrap().unwrap();
        assert_eq!(c.sigma_t(), [1.0, 2.0, 4.0]);
        assert_eq!(c.albedo()[2], 0.75);
        // Round trip through JSON.
        for s in [a, m, e] {
            let back: CoreSpec = serde_json::from_str(&serde_json::to_string(&s).unwrap()).unwrap();
            assert_eq!(back, s);
        }
    }

    #[test]
    fn bad_cores_say_why() {
        let e = serde_json::from_str::<CoreSpec>(r#"{"measured": "marble", "gg": 0}"#).unwrap_err().to_string();
        assert!(e.contains("unknown field `gg`"), "{e}");
        let e = serde_json::from_str::<CoreSpec>("\"glass\"").unwrap_err().to_string();
        assert!(e.contains("absorber"), "{e}");
        let m: CoreSpec = serde_json::from_str(r#"{"measured": "jelly"}"#).unwrap();
        assert!(m.resolve().unwrap_err().1.contains("marble"));
        let m: CoreSpec = serde_json::from_str(r#"{"sigma_s": [1, -2, 3], "sigma_a": [0, 0, 1]}"#).unwrap();
        assert_eq!(m.resolve().unwrap_err().0, "sigma_s[1]");
        let m: CoreSpec = serde_json::from_str(r#"{"measured": "skin1", "g": 1.0}"#).unwrap();
        assert_eq!(m.resolve().unwrap_err().0, "g");
    }
}
