"""The vehicle's estimators: from the noisy measurements to the pose, speeds and current the controllers
use (docs/model.md, MHE and observer).

``mhe`` the kinematic moving horizon estimator (4.44)–(4.51); ``observer`` the ocean-current observer
(4.52)–(4.58); ``sway`` the model-based sway estimate beside it; ``mhe_nav`` the sway-aware MHE that
estimates pose, relative velocities and the current in one problem (in place of the other three).
"""
