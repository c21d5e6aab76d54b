"""Agents layer: PPO (:mod:`jaxforge.agents.ppo`), its networks, and the gradient fine-tuning through the
differentiable twin (:mod:`jaxforge.agents.finetune`).  Knows environments only through the gymnax-shaped
interface and the wrappers' conventions, never an application."""
