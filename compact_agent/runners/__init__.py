"""Running policies in envs: the policy registry and episode loop (`rollout`), any policy by name as one gymnasium
object (`gym_policy`), closed-loop evaluation (`evaluate`, `batched_eval`), GIFs (`render`), stable-baselines3
adapters (`sb3`) and the worker pool (`workers`, `ray_backend`)."""
