from torchrl_maad.data.demos import (
    DemoFormatError,
    DemoMetadata,
    ExpertDemos,
    load_demos,
)

__all__ = ["DemoFormatError", "DemoMetadata", "ExpertDemos", "load_demos"]
