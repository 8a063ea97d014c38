"""The nerfstudio plugin: semantic-splatfacto's config, model, field and datamanager."""

import warnings

# nerfstudio 1.1.5 decorates functions with torch.jit.script, which torch ≥ 2.10 calls deprecated at import; the
# warning says nothing to our users (ns-siren-register printed it while writing its run).
warnings.filterwarnings("ignore", message="`torch.jit.script` is deprecated", category=FutureWarning)
