//! Robot input parsing: CRTK JSON datagrams and recordings.
pub mod crtk_udp;
pub mod replay;
