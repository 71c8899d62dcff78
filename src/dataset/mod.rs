//! Readers and writers for the sequence folder formats of `../shared/data`: KITTI `poses.txt`,
//! `calib.txt`, the `pairs_gap5-13.txt` pair files and SuperGlue's pairs-with-ground-truth files.
