"""meco_policy package."""
