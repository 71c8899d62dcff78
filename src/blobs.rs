//! Clip and frame files on disk: written to a temp file, fsynced, then renamed into place.
