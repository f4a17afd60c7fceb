"""The model: effdet branches, fusion sets, module bank with per-frame routing, scene classifier."""
import warnings

# effdet 0.4.1 decorates functions with torch.jit.script, which torch 2.14 deprecates with a
# FutureWarning at import: noise on every command's stderr, nothing a user can act on.
warnings.filterwarnings("ignore", message=r"`torch\.jit\.script` is deprecated", category=FutureWarning)
