"""The dataset builder: gameplay videos to paired AST / MineCLIP window embeddings in a
``DS/`` folder."""
