//! A summary of any MCAP file.
