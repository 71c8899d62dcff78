//! `dashpose eval`: pair files → pipeline modes → AUC tables.
