"""denoise: preprocessing filters and a per-frame sharpness measure."""
