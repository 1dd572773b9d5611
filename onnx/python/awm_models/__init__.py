"""PyTorch reference models of awm (see onnx/CONTRACT.md): configurations, the six graphs'
modules, losses and optimiser, Euler integration, ONNX export and contract validation."""

from .config import CONFIGS, PAPER, REALTIME, ModelConfig, TransformerSpec, get_config
from .integrate import integrate, next_context, tick
from .models import GRAPH_CLASSES, build, param_count

__all__ = ["CONFIGS", "PAPER", "REALTIME", "ModelConfig", "TransformerSpec", "get_config",
           "integrate", "next_context", "tick", "GRAPH_CLASSES", "build", "param_count"]
