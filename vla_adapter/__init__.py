"""vla_adapter: fine-tune vision-language-action policies with a swappable action head."""

__version__ = "0.1.0"

__all__ = ["PolicyConfig", "VLAPolicy", "__version__"]


def __getattr__(name):
    # Lazy, so `import vla_adapter.heads` does not pull in transformers.
    if name == "PolicyConfig":
        from vla_adapter.config import PolicyConfig

        return PolicyConfig
    if name == "VLAPolicy":
        from vla_adapter.policy import VLAPolicy

        return VLAPolicy
    raise AttributeError(f"module 'vla_adapter' has no attribute {name!r}")
