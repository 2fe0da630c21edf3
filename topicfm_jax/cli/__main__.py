from topicfm_jax.cli.main import main

raise SystemExit(main())
