//! Robot input parsing: sawSocketStreamer JSON datagrams, upsampling a slow stream to 1 kHz, and
//! recordings.
pub mod crtk_udp;
pub mod replay;
pub mod upsample;

#[cfg(test)]
mod fuzz;
