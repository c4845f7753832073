"""The ``vizloc`` command line: glue over the library (the web commands are registered by
``app``)."""
