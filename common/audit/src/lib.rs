//! Hash-chained audit logs (being written).
