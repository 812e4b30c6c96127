"""The headless worker: the projection loop (:mod:`.loop`), the runner that assembles a session from
a scene and the settings (:mod:`.runner`), the RF scanner job (:mod:`.scan`), the site file and
the settings (:mod:`.site_config`), the status line (:mod:`.status`).  ``run_projection.py`` is
its command line: it parses the arguments and calls :func:`.runner.run_cli`."""
