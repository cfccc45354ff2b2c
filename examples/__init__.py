"""Reference implementations that use flowguard (never imported by flowguard itself)."""
