//! `vpd bench perception` (filled in below).
