"""Active sensing (Kwok and Fox, IROS 2004): Fig. 3, Table 1 and the diagnostics; see `.figures`."""
