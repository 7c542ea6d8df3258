"""BVH folders -> trained VQ-PAE -> embedded frames -> phase windows and index -> bundle."""
