"""Built-in methods, one small file each, registered on import (see ``methods.method``)."""
