"""orgd: the organisation daemon. Creates chains, shares them, posts roles and tasks."""
