// Preallocated sample store for the dashboard: one Float64Array per channel, written as a ring
// with a mirrored second half (sample i lives at slot i % cap AND at slot i % cap + cap), so the
// newest n samples are always one contiguous subarray without copying or wrapping logic.
// Memory is fixed at construction: 2 * cap * 8 bytes per channel, whatever the run length.
// Missing data (the stream skipped ahead, a reconnect) is stored as a break row: every channel
// NaN but the ones given (the time), its absolute index listed in breaks, so whoever draws the
// samples can leave a hole there instead of joining the samples on either side.

export class SampleRing {
  /**
   * @param {string[]} channels names of the stored channels (others in a frame are ignored)
   * @param {number} capacity samples kept per channel
   */
  constructor(channels, capacity) {
    this.channels = channels.slice();
    this.cap = Math.max(16, Math.floor(capacity));
    this.data = Object.create(null);
    for (const name of this.channels) this.data[name] = new Float64Array(2 * this.cap).fill(NaN);
    this.count = 0; // samples written since the last clear (absolute ring index of the next one)
    this.epoch = 0; // incremented by clear(): cached views of the old contents are invalid
    this.breaks = []; // absolute indices of the break rows still held, ascending
  }

  clear() {
    for (const name of this.channels) this.data[name].fill(NaN);
    this.count = 0;
    this.epoch++;
    this.breaks.length = 0;
  }

  get size() {
    return Math.min(this.count, this.cap);
  }

  /**
   * Append n samples: rows from..from+n-1 of columns. columns maps channel name -> array-like
   * (missing channels are stored as NaN); derived maps channel name -> number (the same value
   * for all n samples).
   */
  push(columns, n, derived, from = 0) {
    if (n <= 0) return;
    const cap = this.cap;
    // more samples than fit: only the newest cap of them are kept
    const skip = n > cap ? n - cap : 0;
    const base = this.count + skip;
    for (const name of this.channels) {
      const dst = this.data[name];
      const src = columns[name];
      const dv = derived && name in derived ? derived[name] : undefined;
      for (let j = skip; j < n; j++) {
        const v = src !== undefined ? +src[from + j] : dv !== undefined ? dv : NaN;
        const s = (base + j - skip) % cap;
        dst[s] = v;
        dst[s + cap] = v;
      }
    }
    this.count += n;
    this.pruneBreaks();
  }

  /**
   * Append a break row (data missing between the rows before and after it): values maps
   * channel name -> number (e.g. {t: ...}, keeping the time ascending), all others are NaN.
   */
  pushBreak(values) {
    const cap = this.cap;
    const s = this.count % cap;
    for (const name of this.channels) {
      const v = values && name in values ? +values[name] : NaN;
      this.data[name][s] = v;
      this.data[name][s + cap] = v;
    }
    this.breaks.push(this.count);
    this.count++;
    this.pruneBreaks();
  }

  pruneBreaks() {
    const lo = this.count - this.cap;
    let k = 0;
    while (k < this.breaks.length && this.breaks[k] < lo) k++;
    if (k) this.breaks.splice(0, k);
  }

  /** Indices into view(name, n) of the break rows among the newest n samples (ascending). */
  breakIndices(n) {
    n = Math.min(n, this.size);
    const abs0 = this.count - n;
    const out = [];
    for (const b of this.breaks) if (b >= abs0) out.push(b - abs0);
    return out;
  }

  /** Contiguous view of the newest n samples of a channel (oldest first). */
  view(name, n) {
    n = Math.min(n, this.size);
    const start = (this.count - n) % this.cap;
    return this.data[name].subarray(start, start + n);
  }

  /** Newest value of a channel (NaN when empty). */
  last(name) {
    if (this.count === 0) return NaN;
    const s = (this.count - 1) % this.cap;
    return this.data[name][s];
  }
}

/** First index i in the ascending array a (within [lo, hi)) with a[i] >= v. */
export function lowerBound(a, v, lo = 0, hi = a.length) {
  while (lo < hi) {
    const mid = (lo + hi) >>> 1;
    if (a[mid] < v) lo = mid + 1;
    else hi = mid;
  }
  return lo;
}
