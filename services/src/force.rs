//! force-synthesis (pending)
pub const SERVICE: &str = "force-synthesis"; pub fn run(_a: &crate::common::ServiceArgs) -> anyhow::Result<()> { Ok(()) }
