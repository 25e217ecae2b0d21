"""Per-mesh antipodal analysis (ray casting + FCL) and physical validation (MuJoCo)."""
