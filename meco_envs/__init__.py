"""meco_envs package."""
