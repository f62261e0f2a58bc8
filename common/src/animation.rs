//! Scene animation: glTF node animations sampled per frame (being written).
