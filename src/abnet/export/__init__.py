"""A trained safe policy or a safety filter as one graph: ``torch.export``, AOTInductor, ONNX."""

from ._export import EXPORT_FORMATS as EXPORT_FORMATS
from ._export import ExportInfo as ExportInfo
from ._export import SafePolicyGraph as SafePolicyGraph
from ._export import export_policy as export_policy
from ._export import load_exported as load_exported
from ._filter import SafetyFilterGraph as SafetyFilterGraph
from ._filter import export_filter as export_filter
