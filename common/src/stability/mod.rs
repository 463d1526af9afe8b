//! The teleoperator as a two-port and Llewellyn's absolute stability, checked
//! numerically over all frequencies (DESIGN §5), and a gain designer.
