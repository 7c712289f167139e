//! `[camera.gstreamer]`: the pipelines of `camera.source = "gstreamer"` (camera-ingest built with
//! the `gstreamer` feature). The runtime appends its own `videoconvert ! videoscale ! capsfilter !
//! appsink` to each, so a pipeline only has to produce raw or decoded video.

use crate::validate::Problems;
use serde::Deserialize;

/// One pipeline per view (`left`, `right`) or one side-by-side stereo pipeline (`stereo`: the
/// left half of each buffer is the left view).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GstreamerConfig {
    /// gst-launch syntax, e.g. `v4l2src device=/dev/video0 ! image/jpeg ! jpegdec`.
    pub left: Option<String>,
    pub right: Option<String>,
    /// Instead of `left`/`right`: one pipeline whose frames hold both views side by side.
    pub stereo: Option<String>,
    /// Left and right buffers whose capture times differ by more than this are not a pair; the
    /// older one is dropped and counted.
    pub pair_tolerance_ms: f64,
}

impl Default for GstreamerConfig {
    fn default() -> Self {
        Self { left: None, right: None, stereo: None, pair_tolerance_ms: 10.0 }
    }
}

/// Which pipelines a valid `[camera.gstreamer]` describes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum GstreamerViews<'a> {
    /// `left` and `right`, one pipeline each.
    Separate { left: &'a str, right: &'a str },
    /// `stereo`, side by side.
    SideBySide(&'a str),
}

impl GstreamerConfig {
    /// The configured pipelines; `None` unless exactly one of the two layouts is given.
    pub fn views(&self) -> Option<GstreamerViews<'_>> {
        match (given(&self.left), given(&self.right), given(&self.stereo)) {
            (Some(left), Some(right), None) => Some(GstreamerViews::Separate { left, right }),
            (None, None, Some(stereo)) => Some(GstreamerViews::SideBySide(stereo)),
            _ => None,
        }
    }

    /// Problems under `camera.gstreamer.*` (called when `camera.source = "gstreamer"`).
    pub fn validate(&self, p: &mut Problems) {
        let fields = [("left", &self.left), ("right", &self.right), ("stereo", &self.stereo)];
        let mut blank = false;
        for (key, value) in fields {
            if value.is_some() && given(value).is_none() {
                blank = true;
                p.push(
                    format!("camera.gstreamer.{key}"),
                    "is empty: give a pipeline such as \"videotestsrc is-live=true\"",
                );
            }
        }
        if !blank && self.views().is_none() {
            let (left, right, stereo) = (given(&self.left), given(&self.right), given(&self.stereo));
            let (key, message) = match (left, right, stereo) {
                (_, _, Some(_)) => ("stereo", "give either camera.gstreamer.stereo or .left and .right, not both"),
                (None, _, None) => {
                    ("left", "required when camera.source = \"gstreamer\" (with .right, or give .stereo instead)")
                }
                _ => ("right", "required with camera.gstreamer.left (one pipeline per view)"),
            };
            p.push(format!("camera.gstreamer.{key}"), message);
        }
        p.range("camera.gstreamer.pair_tolerance_ms", self.pair_tolerance_ms, 0.0, 1000.0);
    }
}

/// A pipeline that is present and not blank.
fn given(pipeline: &Option<String>) -> Option<&str> {
    pipeline.as_deref().filter(|s| !s.trim().is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(config: &GstreamerConfig) -> Vec<String> {
        let mut p = Problems::new();
        config.validate(&mut p);
        p.0.into_iter().map(|p| p.key).collect()
    }

    #[test]
    fn one_layout_is_required_and_named() {
        let s = |t: &str| Some(t.to_owned());
        assert_eq!(keys(&GstreamerConfig::default()), ["camera.gstreamer.left"]);
        let only_left = GstreamerConfig { left: s("videotestsrc"), ..GstreamerConfig::default() };
        assert_eq!(keys(&only_left), ["camera.gstreamer.right"]);
        let both = GstreamerConfig { left: s("a"), right: s("b"), stereo: s("c"), ..GstreamerConfig::default() };
        assert_eq!(keys(&both), ["camera.gstreamer.stereo"]);
        let blank = GstreamerConfig { stereo: s("  "), ..GstreamerConfig::default() };
        assert_eq!(keys(&blank), ["camera.gstreamer.stereo"]);
        let nan =
            GstreamerConfig { stereo: s("videotestsrc"), pair_tolerance_ms: f64::NAN, ..GstreamerConfig::default() };
        assert_eq!(keys(&nan), ["camera.gstreamer.pair_tolerance_ms"]);
        let ok = GstreamerConfig { left: s("a"), right: s("b"), ..GstreamerConfig::default() };
        assert!(keys(&ok).is_empty());
        assert_eq!(ok.views(), Some(GstreamerViews::Separate { left: "a", right: "b" }));
    }
}
