//! Durable object sessions: atomic, checksummed, versioned files in the data directory.
