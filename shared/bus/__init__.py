"""The bus contract: key expressions, message types, the codec and the Bus interface."""
