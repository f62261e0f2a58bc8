//! The ray tracer (being written).
