"""Videos of the coupled pair walking, with its forces: the rollouts (rollout), the scene
and its force arrows (scene), and the frames written as MP4 or GIF (video)."""
