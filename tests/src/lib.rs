//! Workspace-level live tests live in `tests/tests/`.
