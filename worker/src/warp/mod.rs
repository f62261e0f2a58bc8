//! 3D warping, compositing, masks and motion-compensated antialiasing for walkthroughs (being written).
