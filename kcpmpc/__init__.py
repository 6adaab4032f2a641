"""kcpmpc: safe navigation with Koopman models, conformal prediction and model predictive control."""
__version__ = "0.1.0"
