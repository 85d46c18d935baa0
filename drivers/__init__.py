"""Plant backends implementing rt_core.plant.Plant, looked up by name and imported lazily."""
