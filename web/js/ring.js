// Preallocated sample store for the dashboard: one Float64Array per channel, written as a ring
// with a mirrored second half (sample i lives at slot i % cap AND at slot i % cap + cap), so the
// newest n samples are always one contiguous subarray without copying or wrapping logic.
// Memory is fixed at construction: 2 * cap * 8 bytes per channel, whatever the run length.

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
  }

  clear() {
    for (const name of this.channels) this.data[name].fill(NaN);
    this.count = 0;
    this.epoch++;
  }

  get size() {
    return Math.min(this.count, this.cap);
  }

  /**
   * Append n samples. columns maps channel name -> array-like of length >= n (missing channels
   * are stored as NaN); derived maps channel name -> number (the same value for all n samples).
   */
  push(columns, n, derived) {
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
        const v = src !== undefined ? +src[j] : dv !== undefined ? dv : NaN;
        const s = (base + j - skip) % cap;
        dst[s] = v;
        dst[s + cap] = v;
      }
    }
    this.count += n;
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
