//! Frame EXR/PNG reading and writing (being written).
