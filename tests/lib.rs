//! Shared helpers of the black-box tests (booting the real server on port 0, fixtures).
