"""render(): an RGB time-space strip per scenario, position up (downstream at the top), env steps
to the right (the newest last), coloured by the mean speed of each position bin over all lanes
on the colours of microsim.output.plots.timespace (red stopped, green free), AVs black, empty road grey."""
import numpy as np

HEIGHT = 128        # position bins of a frame [-]
WIDTH = 256         # env steps a frame shows [-]
SPEED_CMAP = "RdYlGn"  # as microsim.output.plots.SPEED_CMAP; named here so rendering never selects a plot backend
EMPTY_RGB = (200, 200, 200)  # a bin without vehicles, grey [0-255]
AV_RGB = (0, 0, 0)           # a bin holding an AV, black [0-255]


def _palette():
    from matplotlib import colormaps  # the colour table only: no pyplot, no backend
    return (colormaps[SPEED_CMAP](np.linspace(0.0, 1.0, 256))[:, :3] * 255).round().astype(np.uint8)


class TimeSpaceStrip:
    """The last WIDTH env steps of each scenario of a batch, one column per env step."""

    def __init__(self, lengths, vmax):
        B = len(lengths)
        self.length = np.asarray(lengths, np.float64)  # road or ring length per scenario [m]
        self.vmax = float(vmax)                        # speed at the top of the colour scale [m/s]
        self.speed = np.full((B, WIDTH, HEIGHT), np.nan, np.float32)  # mean speed per bin [m/s], NaN = empty
        self.av = np.zeros((B, WIDTH, HEIGHT), np.bool_)
        self.palette = _palette()

    def clear(self, rows):
        self.speed[rows] = np.nan
        self.av[rows] = False

    def push(self, state, rows):
        """Shift the strips of `rows` one column left and draw their vehicles in the new last one."""
        rows = np.asarray(rows, np.int64)
        R = rows.size
        self.speed[rows, :-1], self.av[rows, :-1] = self.speed[rows, 1:], self.av[rows, 1:]
        r, i = np.nonzero(state.active[rows])
        b = rows[r]
        pos = np.mod(state.x[b, i], self.length[b]) / self.length[b]  # rings wrap; open roads stay below 1
        cell = r * HEIGHT + np.minimum((pos * HEIGHT).astype(np.int64), HEIGHT - 1)
        total = np.bincount(cell, weights=state.v[b, i], minlength=R * HEIGHT)
        count = np.bincount(cell, minlength=R * HEIGHT)
        with np.errstate(invalid="ignore", divide="ignore"):
            self.speed[rows, -1] = (total / count).reshape(R, HEIGHT)
        self.av[rows, -1] = (np.bincount(cell, weights=state.is_av[b, i], minlength=R * HEIGHT) > 0).reshape(R, HEIGHT)

    def frame(self, row):
        """(HEIGHT, WIDTH, 3) uint8 image of one scenario."""
        s = self.speed[row].T[::-1]  # (position, time), downstream on top
        idx = np.clip(np.nan_to_num(s / self.vmax, nan=0.0) * 255, 0, 255).astype(np.int64)
        img = self.palette[idx]
        img[np.isnan(s)] = EMPTY_RGB
        img[self.av[row].T[::-1]] = AV_RGB
        return img
