//! BOP datasets: reading and writing scenes, cameras, ground truth and result CSVs.
