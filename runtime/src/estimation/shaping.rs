//! Output shaping for displays (placeholder, filled in below).
/// Shaping settings.
#[derive(Debug, Clone, Default)]
pub struct ShapingParams;
/// The shaper.
#[derive(Debug, Clone, Default)]
pub struct Shaper;
