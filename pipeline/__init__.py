"""pipeline: conventions shared by all stages, pose and eval stages, and orchestration."""
