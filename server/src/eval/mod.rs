//! Pose metrics (ADD, ADD-S, rotation/translation error), tables, plots and overlay pictures.
